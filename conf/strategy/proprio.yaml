# The proprio net alone (hyperparameters: conf/unimodal/).
_target_: fillsense.strategies.kinds.Unimodal
name: proprio
modalities: [proprio]

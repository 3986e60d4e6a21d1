# The vision net alone (hyperparameters: conf/unimodal/).
_target_: fillsense.strategies.kinds.Unimodal
name: vision
modalities: [vision]

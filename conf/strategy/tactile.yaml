# The tactile net alone (hyperparameters: conf/unimodal/).
_target_: fillsense.strategies.kinds.Unimodal
name: tactile
modalities: [tactile]

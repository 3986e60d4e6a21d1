# The tactile net alone (hyperparameters: conf/unimodal/).
name: tactile
kind: unimodal
modalities: [tactile]

# The proprio net alone (hyperparameters: conf/unimodal/).
name: proprio
kind: unimodal
modalities: [proprio]

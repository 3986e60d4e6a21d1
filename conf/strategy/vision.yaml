# The vision net alone (hyperparameters: conf/unimodal/).
name: vision
kind: unimodal
modalities: [vision]

# Any one sense's net alone (hyperparameters: conf/unimodal/): strategy=unimodal modalities=[<sense>].
# vision, tactile and proprio have a yaml of their own, named after the sense.
_target_: fillsense.strategies.kinds.Unimodal
name: unimodal
modalities: []

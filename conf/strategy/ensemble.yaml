# A stacked ensemble (strategies/ensemble.py): the log-linear pool of every sense's unimodal
# net and the fusions below, its member weights (in [0, 1]) and class bias fit on their
# out-of-fold class probabilities over `inner_folds` inner folds of the training rows (fewer where
# the split's groups allow fewer, at least 2), the outer validation never read before the
# final evaluation. Each member alone is one of its candidates, and so is the product vote.
# Every member is trained on each fold's rest and evaluated as the mean of its fold models
# (the ones the weights were fit on): each sense's net and each fusion train inner_folds times
# more than alone, so the ensemble is not in make demo's sweep (docs/training.md).
defaults:
  - /strategy@fusions.mid_fusion: mid_fusion
  - /strategy@fusions.sensor_fusion: sensor_fusion
  - _self_

_target_: fillsense.strategies.ensemble.StackedEnsemble
name: ensemble
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
inner_folds: 3

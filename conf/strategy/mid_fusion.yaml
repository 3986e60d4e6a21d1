# A net on the concatenated unimodal outputs, trained on their training-split outputs as the
# experiment's stacking group says (conf/stacking/: cross_fit by default, in_sample the paper's).
defaults:
  - /optimizer@optimizer: adam   # conf/optimizer/
  - _self_

_target_: fillsense.strategies.kinds.MidFusion
name: mid_fusion
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
epochs: 10
batch_size: 5
batches_per_read: 16       # batches per loader read, stepped one by one (conf/unimodal/paper.yaml)
sense_dropout: 0.0          # per training sample, each sense dropped with this probability (>= 1 kept)
sense_dropout_mode: replace   # the sample seen dropped; paired: whole and dropped in the same step
# The old names of stacking.method, stacking.folds and stacking.evaluate_with: aliases, so that
# strategy.stacking=in_sample keeps working (read as stacking.method=in_sample, with a warning).
stacking: null
folds: null
evaluate_with: null

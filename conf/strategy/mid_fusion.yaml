# A net on the concatenated unimodal outputs. in_sample trains it on the unimodal nets' own
# training-set outputs (the paper); cross_fit on out-of-fold outputs, so it never learns from
# over-confident in-sample predictions.
_target_: fillsense.strategies.kinds.MidFusion
name: mid_fusion
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
stacking: cross_fit
folds: 5
# cross_fit only: what the trained fusion net is evaluated (and predicts) through. full: the
# unimodal nets trained on the whole training split (more data, more confident than the fold
# nets whose outputs it was trained on); fold_mean: the mean of the fold nets' probabilities,
# the inputs it was trained on. Measured against each other in the README.
evaluate_with: full
net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001, fused: true}
epochs: 10
batch_size: 5
batches_per_read: 16       # batches per loader read, stepped one by one (conf/unimodal/paper.yaml)

# The unimodal nets every strategy of a seed shares (trained once, kept in the model store).
# batch_size: rows per optimizer step. batches_per_read: batches the loader reads at once; they
# are still stepped through one by one (the same updates), and Lightning's cost per batch, more
# than a tiny MLP's step, is paid once for them. Adam fused: one kernel for all parameters.
# No model selection, no calibration: fixed epochs, as in the paper (conf/unimodal/selected.yaml
# is the default recipe).
name: paper
# The recipe of each type of sense (image: a CNN, vector: an MLP), and one entry per sense
# that has its own (here the paper's three; unimodal.<sense>.epochs=.. overrides one); a
# sense without an entry is trained by its type's recipe.
image: &image
  net: {_target_: fillsense.nets.build_cnn, blocks: 8, channels: 16, dense: 64}
  optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001, fused: true}
  epochs: 10
  batch_size: 32
  batches_per_read: 1
vector: &vector
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001, fused: true}
  epochs: 10
  batch_size: 32
  batches_per_read: 16
vision: *image
tactile: *vector
proprio:
  <<: *vector
  epochs: 50       # the paper: proprioception needs far more epochs to converge

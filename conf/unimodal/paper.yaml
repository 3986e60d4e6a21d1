# The unimodal nets every strategy of a seed shares (trained once, kept in the model store).
# batch_size: rows per optimizer step. batches_per_read: batches the loader reads at once; they
# are still stepped through one by one (the same updates), and Lightning's cost per batch, more
# than a tiny MLP's step, is paid once for them. Each entry's optimizer: conf/optimizer/, by
# the defaults list (an entry that a YAML alias copies too: the alias copies this file's text,
# not what the defaults list adds). No model selection, no calibration: fixed epochs, as in the
# paper (conf/unimodal/selected.yaml is the default recipe).
defaults:
  - /optimizer@image.optimizer: adam
  - /optimizer@vector.optimizer: adam
  - /optimizer@vision.optimizer: adam
  - /optimizer@tactile.optimizer: adam
  - /optimizer@proprio.optimizer: adam
  - _self_
name: paper
# The recipe of each type of sense (image: a CNN, vector: an MLP), and one entry per sense
# that has its own (here the paper's three; unimodal.<sense>.epochs=.. overrides one); a
# sense without an entry is trained by its type's recipe.
image: &image
  net: {_target_: fillsense.nets.build_cnn, blocks: 8, channels: 16, dense: 64}
  epochs: 10
  batch_size: 32
  batches_per_read: 1
vector: &vector
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  epochs: 10
  batch_size: 32
  batches_per_read: 16
vision: *image
tactile: *vector
proprio:
  <<: *vector
  epochs: 50       # the paper: proprioception needs far more epochs to converge

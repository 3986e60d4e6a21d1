# The default recipe: the paper's nets with model selection. An inner validation set is carved
# from the training split by the outer split's rule (whole recordings, stratified by class,
# under split=recording; the outer validation split is never seen before the final
# evaluation); each net trains for at most `epochs`, EarlyStopping stops it when the inner
# `monitor` has not improved for `patience` epochs and ModelCheckpoint keeps its best epoch;
# then one temperature per net is fitted on the inner set (calibrated probabilities for the
# votes and the stacking) and stored with the net. refit: the same initial weights are then
# trained on the whole training split for the selected number of epochs (keeping the
# temperature), so the kept net has seen every training lift. AdamW: decoupled weight decay; the
# learning rate follows a cosine over the epochs. batch_size / batches_per_read as in
# conf/unimodal/paper.yaml. The MLPs: half the paper's learning rate on twice its batch (a
# steadier inner loss for the early stopping to read; measured on the known-answer data of
# tests/knownanswer.py, README "Model selection and calibration").
name: selected
# The recipe of each type of sense (image: a CNN, vector: an MLP), and one entry per sense
# that has its own (here the paper's three; unimodal.<sense>.epochs=.. overrides one); a
# sense without an entry is trained by its type's recipe.
image: &image
  net: {_target_: fillsense.nets.build_cnn, blocks: 8, channels: 16, dense: 64}
  optimizer: {_target_: torch.optim.AdamW, _partial_: true, lr: 0.001, weight_decay: 0.01, fused: true}
  lr_schedule: {_target_: torch.optim.lr_scheduler.CosineAnnealingLR, _partial_: true, T_max: "${..epochs}"}
  epochs: 30             # at most
  batch_size: 32
  batches_per_read: 1
  selection: {inner_fraction: 0.2, monitor: loss, patience: 5, min_delta: 0.0, refit: true}
  calibrate: true
vector: &vector
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  optimizer: {_target_: torch.optim.AdamW, _partial_: true, lr: 0.0005, weight_decay: 0.01, fused: true}
  lr_schedule: {_target_: torch.optim.lr_scheduler.CosineAnnealingLR, _partial_: true, T_max: "${..epochs}"}
  epochs: 100            # at most
  batch_size: 64
  batches_per_read: 16
  selection: {inner_fraction: 0.2, monitor: loss, patience: 20, min_delta: 0.0, refit: true}
  calibrate: true
vision: *image
tactile: *vector
proprio: *vector

defaults:
  - paper@fallback
  - /optimizer@image.optimizer: adamw
  - /optimizer@vector.optimizer: adamw
  - /optimizer@vision.optimizer: adamw
  - /optimizer@tactile.optimizer: adamw
  - /optimizer@proprio.optimizer: adamw
  - _self_
# The default recipe: the paper's nets with model selection. Inner validation rows are carved
# from the training split by the outer split's rule (whole recordings, stratified by class,
# under split=recording; the outer validation split is never seen before the final
# evaluation): `folds` of them, each held out once (k-fold cross-validation; folds: 1 is one
# inner set of `inner_fraction` instead). On each, every candidate of `capacity` trains for at
# most `epochs`, stops when its inner `monitor` has not improved for `patience` epochs and is
# kept at its best epoch (strategies/search.py); the best candidate by mean inner metric wins,
# and one temperature per net is fitted on its logits of all inner rows (calibrated probabilities for the votes and the stacking). refit:
# the same initial weights are then trained on the whole training split for the folds' mean
# best epoch count (keeping the temperature), so the kept net has seen every training lift
# (folds > 1 needs it); refit_length: steps trains it for the folds' optimizer steps instead
# (on the test world no net's accuracy or ECE differed; the soft vote's accuracy rose and its
# calibration worsened: docs/selection.md). 3 folds against one inner set of a fifth: every training lift helps
# select and calibrate (docs/selection.md). AdamW: decoupled weight
# decay; the learning rate follows a cosine over the epochs. batch_size / batches_per_read as
# in conf/unimodal/paper.yaml. The MLPs: half the paper's learning rate on twice its batch (a
# steadier inner loss for the early stopping to read; measured on the known-answer data of
# tests/knownanswer.py, docs/selection.md).
name: selected
# The recipe of each type of sense (image: a CNN, vector: an MLP), and one entry per sense
# that has its own (here the paper's three; unimodal.<sense>.epochs=.. overrides one); a
# sense without an entry is trained by its type's recipe.
image: &image
  net: {_target_: fillsense.nets.build_cnn, blocks: 8, channels: 16, dense: 64}
  lr_schedule: {_target_: torch.optim.lr_scheduler.CosineAnnealingLR, _partial_: true, T_max: "${..epochs}"}
  epochs: 30             # at most
  batch_size: 32
  batches_per_read: 1
  folds_at_once: false   # a CNN's step is arithmetic: one fold's activations at a time
  # The CNN keeps the epoch of best inner accuracy over its whole budget (patience = epochs):
  # with lifts held out its inner loss is lowest after 3-5 epochs, while its accuracy on new
  # lifts still rises (frames of a wrong lift grow confident); selected on the loss it was
  # 3.6 points under the paper's fixed 10 epochs, on accuracy level with them and better
  # calibrated (docs/selection.md).
  selection:
    {folds: 3, inner_fraction: 0.2, monitor: accuracy, patience: "${..epochs}", min_delta: 0.0, refit: true,
     refit_length: epochs,
     capacity: [{net: {channels: 8}}, {net: {channels: 16}}]}
  calibrate: true
vector: &vector
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  optimizer: {lr: 0.0005}  # over conf/optimizer/adamw.yaml's; the aliases below copy it
  lr_schedule: {_target_: torch.optim.lr_scheduler.CosineAnnealingLR, _partial_: true, T_max: "${..epochs}"}
  epochs: 100            # at most
  batch_size: 64
  batches_per_read: 16
  # the selection's folds in one fit, each fold's nets on its own rows' batches: the same
  # steps as one fit per fold, the framework's cost per epoch and per step paid once for all
  folds_at_once: true
  # patience 10: each fold stops 10 epochs after its least inner loss (about 20 epochs, 30 at
  # patience 20), a quarter less time; every strategy within a paired standard error of
  # patience 20 or above it, with lifts and with instances held out (patience 5 lost the soft
  # vote 2.5 +- 1.3 points with instances held out; docs/measurements/2026-12-22.md)
  selection:
    {folds: 3, inner_fraction: 0.2, monitor: loss, patience: 10, min_delta: 0.0, refit: true,
     refit_length: epochs,
     capacity: [{net: {hidden: []}, optimizer: {lr: 0.005}},
                {net: {hidden: [100]}}, {net: {hidden: [100, 100]}},
                {net: {hidden: [100, 100, 100]}}, {net: {hidden: [100, 100, 100, 100]}}]}
  calibrate: true
vision: *image
tactile: *vector
proprio: *vector

# Extra Lightning callbacks, built with hydra.utils.instantiate (the metrics callback is always on).
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: null
  save_last: true      # checkpoints/last.ckpt after every epoch: a killed run resumes from it
  save_top_k: 1
  every_n_epochs: 1

# Extra Lightning callbacks, built with hydra.utils.instantiate (the metrics callback is always on).
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: null
  save_last: true
  save_top_k: 0

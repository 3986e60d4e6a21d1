# Events land in the run directory; `tensorboard --logdir outputs` compares runs (HParams tab).
_target_: lightning.pytorch.loggers.TensorBoardLogger
name: ""
version: ""
default_hp_metric: false

# DDP simulated on the CPU: 2 processes, gloo backend. For testing the distributed path.
_target_: lightning.Trainer
accelerator: cpu
devices: 2
precision: 32-true
strategy: ddp
use_distributed_sampler: false   # the DataModule shards its batches per rank itself
deterministic: true
num_sanity_val_steps: 0
enable_progress_bar: false
log_every_n_steps: 50

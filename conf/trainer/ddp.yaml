# Lightning's own DDP over all GPUs of each node; set num_nodes for a cluster (SLURM sets ranks).
_target_: lightning.Trainer
accelerator: gpu
devices: -1
num_nodes: 1
strategy: ddp
precision: bf16-mixed     # as trainer=gpu
use_distributed_sampler: false   # the DataModule shards its batches per rank itself
deterministic: warn       # as trainer=gpu
num_sanity_val_steps: 0
enable_progress_bar: false
log_every_n_steps: 50

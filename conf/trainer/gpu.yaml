_target_: lightning.Trainer
accelerator: gpu
devices: 1
deterministic: true
num_sanity_val_steps: 0
enable_progress_bar: false
log_every_n_steps: 50

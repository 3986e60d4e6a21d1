_target_: lightning.Trainer
accelerator: cpu
devices: 1
precision: 32-true       # Lightning's; bf16-mixed works on a CPU too, but is slower there
deterministic: true
num_sanity_val_steps: 0
enable_progress_bar: false
log_every_n_steps: 50

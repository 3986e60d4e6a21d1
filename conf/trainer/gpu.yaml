# One GPU. With the device cache (data.device_cache=auto: the cached arrays live in GPU memory,
# batches are drawn there) and channels_last=true, the paper's small nets keep it busy; several
# sweep jobs can share it: hydra/launcher=joblib hydra.launcher.n_jobs=4 (docs/gpu.md).
_target_: lightning.Trainer
accelerator: gpu
devices: 1
precision: bf16-mixed     # autocast to bfloat16 (Ampere and later); 32-true on older cards
deterministic: warn       # deterministic kernels where CUDA has them, a warning where not
num_sanity_val_steps: 0
enable_progress_bar: false
log_every_n_steps: 50

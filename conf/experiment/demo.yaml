# @package _global_
# The paper's protocol at a CPU-friendly size on the default simulated data (make demo):
# 7 strategies x 3 seeds, sample split, the paper's epochs, 64 px, 3-fold cross-fit stacking,
# two local jobs at a time.
defaults:
  - override /hydra/launcher: joblib

experiment_name: demo
data:
  split: {method: sample, val_fraction: 0.2}
  preprocess: {image_size: 64}
strategy:
  folds: 3

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: outputs/sweeps/${experiment_name}
  sweeper:
    params:
      strategy: vision,tactile,proprio,hard_vote,soft_vote,mid_fusion,sensor_fusion
      seed: range(0,3)

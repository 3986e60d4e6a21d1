# @package _global_
# The product's headline at a CPU-friendly size on the default simulated data (make demo):
# the paper's nets and epochs (unimodal=paper), 7 strategies x 3 seeds under both protocols,
# the paper's random sample split and whole lifts held out (the report puts them side by side,
# with the leakage gap), 64 px, 3-fold cross-fit stacking, two local jobs at a time. This is
# the simulator's calibration run (README: "Calibration of the simulator").
defaults:
  - override /unimodal: paper
  - override /hydra/launcher: joblib

experiment_name: demo
data:
  split: {val_fraction: 0.2}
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
      data.split.method: sample,recording
      strategy: ${strategies.paper}
      seed: range(0,3)

# @package _global_
# The product's headline at a CPU-friendly size on the default simulated data (make demo):
# the paper's nets and epochs, the CNN's doubled for the demo's quarter of the paper's samples
# (unimodal=paper_demo), 7 strategies x 3 seeds under both protocols,
# the paper's random sample split and whole lifts held out (the report puts them side by side,
# with the leakage gap), 64 px, two local jobs at a time. This is the simulator's calibration
# run (docs/simulator.md). 2-fold cross-fit stacking: a third less
# training than 3 folds, and on this data no worse (87.5 vs 84.5 % with lifts held out,
# measured 2026-12-14 before the default recipe selected capacities).
defaults:
  - override /unimodal: paper_demo
  - override /hydra/launcher: joblib

experiment_name: demo
data:
  split: {val_fraction: 0.2}
  preprocess: {image_size: 64}
stacking:
  folds: 2

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: outputs/sweeps/${experiment_name}
  sweeper:
    params:
      # strategy first: the unimodal jobs of every protocol (fold) and seed run before any
      # fusion, so only the first fusions can find a net still training and wait on its
      # lock with a core idle, not those of each protocol's block (the order changes no
      # result)
      strategy: ${strategies.paper}
      data.split.method: sample,recording
      seed: range(0,3)

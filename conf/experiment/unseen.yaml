# @package _global_
# Containers it has never seen: every strategy with whole container instances held out, by
# 3-fold cross-validation over the instances (each fold holds out one instance of every
# container kind and trains on the others; each instance held out once) x 3 seeds, under the
# demo's recipe (the paper's nets and epochs, the CNN's doubled: unimodal=paper_demo; 64 px,
# 2-fold cross-fit stacking), so that its
# runs pool with make demo's two protocols into one headline:
#   python -m fillsense.report outputs/sweeps/unseen --with outputs/sweeps/demo
# (make unseen runs both and that report). The default recipe: add unimodal=selected.
defaults:
  - override /unimodal: paper_demo
  - override /hydra/launcher: joblib

experiment_name: unseen
data:
  split: {method: group, group: instance, folds: 3, val_fraction: 0.2}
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
      data.split.fold: range(0,3)
      seed: range(0,3)

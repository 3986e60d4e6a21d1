# @package _global_
# The paper's protocol: all 7 strategies x seeds 0-9, random 80:20 sample split, its epochs and
# batch sizes, 256 px images, and its mid fusion: the fusion net trained on the unimodal nets'
# own training outputs (in_sample stacking; cross_fit stays the default elsewhere).
#   python -m fillsense.train -m experiment=paper [hydra/launcher=joblib]
defaults:
  - override /unimodal: paper
  - override /stacking: in_sample

experiment_name: paper
data:
  split: {method: sample, val_fraction: 0.2}
  preprocess: {image_size: 256}

hydra:
  sweep:
    dir: outputs/sweeps/${experiment_name}
  sweeper:
    params:
      strategy: ${strategies.paper}
      seed: range(0,10)

# @package _global_
# The paper's protocol: all 7 strategies x seeds 0-9, random 80:20 sample split, its epochs and
# batch sizes, 256 px images.
#   python -m fillsense.train -m experiment=paper [hydra/launcher=joblib]
defaults:
  - override /unimodal: paper

experiment_name: paper
data:
  split: {method: sample, val_fraction: 0.2}
  preprocess: {image_size: 256}

hydra:
  sweep:
    dir: outputs/sweeps/${experiment_name}
  sweeper:
    params:
      strategy: vision,tactile,proprio,hard_vote,soft_vote,mid_fusion,sensor_fusion
      seed: range(0,10)

# @package _global_
# The paper's protocol with whole recordings held out (our recommended default): no frame of a
# validation lift was seen in training.
defaults:
  - paper

experiment_name: leakfree
data:
  split: {method: recording, val_fraction: 0.2}

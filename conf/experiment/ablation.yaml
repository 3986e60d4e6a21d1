# @package _global_
# Each fusion strategy over each subset of at least two of the data's senses, seeds 0-4,
# recording split.
#   python -m fillsense.train -m experiment=ablation
experiment_name: ablation
data:
  split: {method: recording, val_fraction: 0.2}

hydra:
  sweep:
    dir: outputs/sweeps/${experiment_name}
  sweeper:
    params:
      strategy: ${strategies.fusions}
      modalities: ${fillsense.subsets:${data.modalities}}   # [vision,tactile],...,[vision,tactile,proprio]
      seed: range(0,5)

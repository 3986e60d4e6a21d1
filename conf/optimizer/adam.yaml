# The optimizers of the nets' recipes, composed into each entry by its defaults list
# (conf/unimodal/paper.yaml: /optimizer@image.optimizer: adam); an entry overrides a value of
# its own (conf/unimodal/selected.yaml: the MLPs' lr). fused: one kernel for all parameters.
_target_: torch.optim.Adam
_partial_: true
lr: 0.001
fused: true

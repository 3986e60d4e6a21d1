# AdamW: Adam with decoupled weight decay (conf/unimodal/selected.yaml); composed as
# conf/optimizer/adam.yaml is.
_target_: torch.optim.AdamW
_partial_: true
lr: 0.001
weight_decay: 0.01
fused: true

from __future__ import annotations

from collections.abc import Sequence

from torch import nn


def dense_stack(in_dim: int, hidden: Sequence[int]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    return nn.Sequential(*layers), in_dim


def build_mlp(*, in_dim: int, num_classes: int, hidden: Sequence[int]) -> nn.Sequential:
    """Dense ReLU layers and an output layer (the paper's tactile / proprioception net); the
    widths ``hidden`` come from the config (conf/unimodal/, conf/strategy/mid_fusion.yaml)."""
    body, width = dense_stack(in_dim, hidden)
    return nn.Sequential(*body, nn.Linear(width, num_classes))

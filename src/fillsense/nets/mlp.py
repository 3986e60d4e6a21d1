from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from fillsense.nets.embeddings import PeriodicEmbedding


def dense_stack(in_dim: int, hidden: Sequence[int]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    return nn.Sequential(*layers), in_dim


def build_mlp(
    *,
    in_dim: int,
    num_classes: int,
    hidden: Sequence[int],
    frequencies: int = 0,
    sigma: float = 1.0,
    embedding_width: int = 16,
) -> nn.Sequential:
    """Dense ReLU layers and an output layer (the paper's tactile / proprioception net); the
    widths ``hidden`` come from the config (conf/unimodal/, conf/strategy/mid_fusion.yaml).
    ``frequencies`` > 0: each input feature first through a periodic embedding of that many
    frequencies (scale ``sigma``) to ``embedding_width`` numbers (``PeriodicEmbedding``);
    0, the default: the paper's net, layer for layer (a stored net's weights load as before)."""
    embed: list[nn.Module] = []
    if frequencies:
        embedding = PeriodicEmbedding(in_dim, int(frequencies), float(sigma), int(embedding_width))
        embed, in_dim = [embedding], embedding.out_dim
    body, width = dense_stack(in_dim, hidden)
    return nn.Sequential(*embed, *body, nn.Linear(width, num_classes))

"""Feature-wise embeddings of a vector sense's numbers, before an MLP's dense layers."""

from __future__ import annotations

import math

import torch
from torch import nn


class PeriodicEmbedding(nn.Module):
    """Each of ``in_dim`` (normalised) features x_j on its own: ``frequencies`` learned
    frequencies c_j (drawn from N(0, ``sigma``^2)), its code [cos(2 pi c_j x_j), sin(2 pi c_j
    x_j)], and a dense ReLU layer of its own to ``width`` numbers (the PLR embedding of
    Gorishniy et al. 2022, "On Embeddings for Numerical Features in Tabular Deep Learning").
    An MLP on raw numbers draws smooth boundaries and needs many units for a threshold on
    one feature; a few sines of each feature give the next layer thresholds and bumps
    along every feature at once, where the fingertips' classes differ (docs/selection.md).
    Out: N x (in_dim * width), each feature's numbers in a block. Elementwise, einsum and
    ReLU: exports to ONNX and TorchScript with the net."""

    def __init__(self, in_dim: int, frequencies: int, sigma: float, width: int) -> None:
        super().__init__()
        if in_dim < 1 or frequencies < 1 or width < 1 or not sigma > 0:
            raise ValueError(
                "a periodic embedding needs in_dim, frequencies and width >= 1 and sigma > 0, "
                f"got {in_dim}, {frequencies}, {width}, {sigma}"
            )
        self.frequencies = nn.Parameter(torch.randn(in_dim, frequencies) * sigma)
        bound = 1.0 / math.sqrt(2 * frequencies)  # nn.Linear's init, per feature
        self.weight = nn.Parameter(
            torch.empty(in_dim, 2 * frequencies, width).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(in_dim, width).uniform_(-bound, bound))

    @property
    def out_dim(self) -> int:
        return self.bias.numel()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angle = 2 * math.pi * self.frequencies * x.unsqueeze(-1)  # N x D x k
        code = torch.cat([torch.cos(angle), torch.sin(angle)], -1)  # N x D x 2k
        out = torch.einsum("ndk,dkw->ndw", code, self.weight) + self.bias
        return torch.relu(out).flatten(1)

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from fillsense.nets.cnn import conv_blocks_for, conv_stack
from fillsense.nets.mlp import dense_stack


class SensorFusionNet(nn.Module):
    """Early fusion: a convolutional arm for the image and a dense arm for the other senses
    (concatenated in sorted modality order), joined and classified. Arms follow the inputs:
    without vision there is no conv arm."""

    def __init__(
        self,
        *,
        dims: dict[str, tuple[int, ...]],
        num_classes: int,
        conv_blocks: int = 4,
        channels: int = 16,
        conv_dense: int = 100,
        arm: Sequence[int] = (100, 100, 100, 100),
        join: int = 100,
        head: Sequence[int] = (100, 100, 100),
    ) -> None:
        super().__init__()
        self.dims = {m: tuple(d) for m, d in dims.items()}
        self.dense_inputs = sorted(m for m in dims if m != "vision")
        width = 0
        self.conv = None
        if "vision" in dims:
            size = dims["vision"][0]
            convs, flat = conv_stack(
                image_size=size, blocks=conv_blocks_for(size, conv_blocks), channels=channels
            )
            self.conv = nn.Sequential(convs, nn.Linear(flat, conv_dense), nn.ReLU())
            width += conv_dense
        self.dense = None
        if self.dense_inputs:
            self.dense, out = dense_stack(sum(dims[m][0] for m in self.dense_inputs), arm)
            width += out
        join_stack, out = dense_stack(width, [join, *head])
        self.head = nn.Sequential(join_stack, nn.Linear(out, num_classes))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.conv is not None:
            parts.append(self.conv(batch["vision"]))
        if self.dense is not None:
            parts.append(self.dense(torch.cat([batch[m] for m in self.dense_inputs], dim=1)))
        return self.head(torch.cat(parts, dim=1))


def build_sensor_fusion(**kwargs) -> SensorFusionNet:
    return SensorFusionNet(**kwargs)

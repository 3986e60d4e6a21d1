from __future__ import annotations

import math

from torch import nn


def conv_blocks_for(image_size: int, wanted: int | None) -> int:
    """Each block halves the image: 8 blocks at 256 px as in the paper, fewer when smaller."""
    most = int(math.log2(image_size))
    return most if wanted is None else min(wanted, most)


def conv_stack(
    *, image_size: int, blocks: int, channels: int, in_channels: int = 3
) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for _ in range(blocks):
        # In place: a conv's backward does not read its output, and the ReLU's reads its own;
        # the same values with one image-sized tensor less to write each block.
        layers += [
            nn.Conv2d(in_channels, channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
        ]
        in_channels = channels
    side = image_size // 2**blocks
    return nn.Sequential(*layers, nn.Flatten()), channels * side * side


def build_cnn(
    *,
    image_size: int,
    num_classes: int,
    blocks: int | None,
    channels: int,
    dense: int,
) -> nn.Sequential:
    """3x3 conv + ReLU + 2x2 max-pool blocks, a dense ReLU layer, the output layer. ``blocks``
    None: as many as the image side allows. The hyperparameters have no defaults here: the
    recipes of conf/unimodal/ give them."""
    convs, flat = conv_stack(
        image_size=image_size, blocks=conv_blocks_for(image_size, blocks), channels=channels
    )
    return nn.Sequential(convs, nn.Linear(flat, dense), nn.ReLU(), nn.Linear(dense, num_classes))

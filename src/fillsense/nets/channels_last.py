"""The convolutions' images and weights in channels-last (NHWC) memory layout
(``channels_last: true``): faster convolutions on GPUs with tensor cores, the same numbers up to
rounding. An option of how a net runs, not of what it is: its weights load into a net of
either layout."""

from __future__ import annotations

import torch
from torch import nn


def _input_channels_last(module: nn.Module, args: tuple) -> tuple | None:
    x = args[0]
    if x.dim() != 4:
        return None
    return (x.contiguous(memory_format=torch.channels_last), *args[1:])


def use_channels_last(net: nn.Module) -> nn.Module:
    """``net`` with every Conv2d's weights and inputs channels-last (a no-op on the inputs
    that already are, as a convolution's and a pooling's outputs then are); nets without
    convolutions are left as they are."""
    for conv in net.modules():
        if isinstance(conv, nn.Conv2d) and not getattr(conv, "_fillsense_channels_last", False):
            conv.to(memory_format=torch.channels_last)
            conv.register_forward_pre_hook(_input_channels_last)
            conv._fillsense_channels_last = True
    return net

"""The normalisation of a sense's cache values into network inputs, and its inverse: the one
formula of the host loader (``datamodule.to_batch``), the device cache (``DeviceCache.batch``)
and the robustness app's corruptions. Torch tensors on any device; ``mean`` and ``std`` are the
sense's float32 statistics (``FillDataModule.norm``) as tensors on the same device. Elementwise
float32 operations in a fixed order: the same numbers on every CPU path."""

from __future__ import annotations

import torch


def normalise(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, image: bool) -> torch.Tensor:
    """Cache values to network inputs: an image sense's uint8 N x S x S x 3 to float32
    N x 3 x S x S of ``(x / 255 - mean) / std`` per channel; a vector sense's N x D to
    ``(x - mean) / std`` as float32 (a float64 ``x`` is computed in float64, then rounded)."""
    if image:
        x = (x.to(torch.float32) / 255.0 - mean) / std
        return x.permute(0, 3, 1, 2).contiguous()
    return ((x - mean) / std).to(torch.float32)


def denormalise(
    x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, image: bool
) -> torch.Tensor:
    """The inverse of ``normalise`` up to float32 rounding: network inputs back to cache
    values, an image's N x 3 x S x S to N x S x S x 3 on the 0-255 scale (float, unrounded
    and unclipped), a vector's to ``x * std + mean``."""
    if image:
        return (x.permute(0, 2, 3, 1) * std + mean) * 255.0
    return x * std + mean

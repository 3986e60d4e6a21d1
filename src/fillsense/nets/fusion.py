from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from fillsense.nets.cnn import conv_blocks_for, conv_stack
from fillsense.nets.mlp import dense_stack

DENSE_ARMS = ("joint", "per_sense")  # how the vector senses enter (SensorFusionNet)


class SensorFusionNet(nn.Module):
    """Early fusion: a convolutional arm for each image sense (``images``, in sorted order)
    and dense arms over the vector senses, joined and classified. ``dense_arms``: ``joint``,
    the paper's one arm over the vector senses concatenated in sorted order, or
    ``per_sense``, an arm of its own for each (a wide sense then cannot crowd a narrow one
    out of the arm's first layer). Arms follow the inputs: without an image sense there is no
    conv arm. The hyperparameters have no defaults here (conf/strategy/sensor_fusion.yaml
    gives them), but ``dense_arms``: runs from before it had the joint arm."""

    def __init__(
        self,
        *,
        dims: dict[str, tuple[int, ...]],
        num_classes: int,
        images: Sequence[str] = (),
        conv_blocks: int | None,
        channels: int,
        conv_dense: int,
        arm: Sequence[int],
        join: int,
        head: Sequence[int],
        dense_arms: str = "joint",
        sense_heads: bool = False,
    ) -> None:
        super().__init__()
        self.dims = {m: tuple(d) for m, d in dims.items()}
        if unknown := sorted(set(images) - set(dims)):
            raise ValueError(f"images {unknown} are not among the inputs {sorted(dims)}")
        self.dense_inputs = sorted(m for m in dims if m not in images)
        arm_width: dict[str, int] = {}
        self.conv = nn.ModuleDict()
        for m in sorted(images):  # created first, in this order: the initial weights follow
            size = dims[m][0]
            convs, flat = conv_stack(
                image_size=size, blocks=conv_blocks_for(size, conv_blocks), channels=channels
            )
            self.conv[m] = nn.Sequential(convs, nn.Linear(flat, conv_dense), nn.ReLU())
            arm_width[m] = conv_dense
        if dense_arms not in DENSE_ARMS:
            raise ValueError(f"dense_arms must be one of {DENSE_ARMS}, got {dense_arms!r}")
        self.dense_arms = dense_arms
        self.dense = None  # the joint arm (the name the paper's weights were stored under)
        self.arms = nn.ModuleDict()  # or one per vector sense
        if self.dense_inputs and dense_arms == "joint":
            self.dense, arm_width[self.dense_inputs[0]] = dense_stack(
                sum(dims[m][0] for m in self.dense_inputs), arm
            )
        elif self.dense_inputs:
            for m in self.dense_inputs:
                self.arms[m], arm_width[m] = dense_stack(dims[m][0], arm)
        join_stack, out = dense_stack(sum(arm_width.values()), [join, *head])
        self.head = nn.Sequential(join_stack, nn.Linear(out, num_classes))

        self.width = out  # of ``embed``: what the output layer reads
        # created last, so that without them the initial weights are as before
        self.sense_heads = nn.ModuleDict()
        if sense_heads:
            if self.dense is not None and len(self.dense_inputs) > 1:
                raise ValueError(
                    "sense heads need an arm per sense, but the vector senses "
                    f"{self.dense_inputs} share one (dense_arms: per_sense)"
                )
            for m in sorted(arm_width):
                self.sense_heads[m] = nn.Linear(arm_width[m], num_classes)

    def arm_outputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each arm's output, in the order the join reads them (the joint arm's under the
        name of its first sense)."""
        parts = {m: arm(batch[m]) for m, arm in self.conv.items()}
        if self.dense is not None:
            joined = torch.cat([batch[m] for m in self.dense_inputs], dim=1)
            parts[self.dense_inputs[0]] = self.dense(joined)
        parts |= {m: arm(batch[m]) for m, arm in self.arms.items()}
        return parts

    def embed(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The joined features (N, ``width``) that the output layer reads."""
        return self._join(self.arm_outputs(batch))

    def _join(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.head[0](torch.cat(list(parts.values()), dim=1))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.head[1](self.embed(batch))

    def outputs(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The logits and, from the sense heads, each sense's own logits from its arm alone:
        trained beside the fused output, they make each arm answer on its own, so the join
        is not left leaning on one sense when another fails (modules.SensorFusionModule)."""
        parts = self.arm_outputs(batch)
        logits = self.head[1](self._join(parts))
        return logits, {m: head(parts[m]) for m, head in self.sense_heads.items()}


def build_sensor_fusion(**kwargs) -> SensorFusionNet:
    """``SensorFusionNet(**kwargs)``: every keyword of it, its hyperparameters without
    defaults."""
    return SensorFusionNet(**kwargs)

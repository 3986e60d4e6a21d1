from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from fillsense.nets.fusion import SensorFusionNet


def lift_lengths(lift: torch.Tensor | None, n: int) -> list[int]:
    """The lengths of the runs of equal ids in ``lift`` (N,): a batch's lifts, each one run
    of rows in time order. None: the whole batch is one lift (a recording predicted alone)."""
    if lift is None:
        return [n]
    ids, counts = torch.unique_consecutive(lift, return_counts=True)
    if len(torch.unique(ids)) != len(ids):
        raise ValueError(
            "a lift's rows are not contiguous in the batch: a temporal model reads each lift "
            "as one run of rows in time order (FillDataModule.loader(..., lifts=True))"
        )
    return counts.tolist()


class TemporalFusionNet(nn.Module):
    """A lift as a sequence. Each sample's senses go through a frame encoder (the sensor
    fusion net: an arm per sense, joined), whose class log-probabilities are that sample's
    own evidence. The scores after sample t read samples 1..t of its lift only (causal, so
    a prefix's scores are the verdict an online robot has at that time): the running mean of
    the evidence, plus a GRU's correction (``hidden`` units, ``layers`` deep; 0 units: none)
    that reads the evidence in time order, for what unfolds over the lift (the load building
    up, slosh, the grip settling). The GRU reads the evidence, not the frame's features: a
    few numbers per step leave it little room to memorise the training lifts. Its output
    layer starts at zero: untrained, it leaves the accumulated evidence (the report's
    log_prob rule) and learns only what improves on it."""

    def __init__(self, *, num_classes: int, hidden: int, layers: int, **frame) -> None:
        """``frame``: the frame encoder's keywords (``SensorFusionNet``'s: dims, images and
        its hyperparameters)."""
        super().__init__()
        self.frame = SensorFusionNet(num_classes=num_classes, **frame)
        if hidden < 0 or (hidden and layers < 1):
            raise ValueError(
                f"the temporal net's GRU: strategy.net.hidden must be >= 0 (0: no GRU) and "
                f"strategy.net.layers >= 1, got hidden={hidden}, layers={layers}"
            )
        self.gru = (
            nn.GRU(num_classes, hidden, num_layers=layers, batch_first=True) if hidden else None
        )
        self.correction = nn.Linear(hidden, num_classes) if hidden else None
        if self.correction is not None:
            nn.init.zeros_(self.correction.weight)
            nn.init.zeros_(self.correction.bias)

    def forward(
        self, batch: dict[str, torch.Tensor], lift: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Class scores (N, C) of each row, from its lift's rows up to it; ``lift`` (N,): each
        row's lift id (a batch's lifts are runs of rows in time order; None: one lift)."""
        return self.outputs(batch, lift)[0]

    def outputs(
        self, batch: dict[str, torch.Tensor], lift: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's scores (``forward``) and its own evidence: the frame encoder's class
        logits (N, C), from that row alone."""
        own = self.frame(batch)
        lengths = lift_lengths(lift, len(own))
        evidence = pad_sequence(own.log_softmax(-1).split(lengths), batch_first=True)
        steps = torch.arange(1, evidence.shape[1] + 1, device=own.device)
        valid = steps[None, :] <= torch.tensor(lengths, device=own.device)[:, None]
        scores = evidence.cumsum(1) / steps[None, :, None].to(evidence.dtype)
        if self.gru is not None:
            # padding at a lift's end cannot reach its earlier steps (one direction)
            scores = scores + self.correction(self.gru(evidence)[0])
        return scores[valid], own


def build_temporal_fusion(**kwargs) -> TemporalFusionNet:
    """``TemporalFusionNet(**kwargs)``: every keyword of it, its hyperparameters without
    defaults."""
    return TemporalFusionNet(**kwargs)

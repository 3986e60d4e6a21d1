from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from fillsense.nets.fusion import SensorFusionNet
from fillsense.nets.mlp import build_mlp

# A batch of samples as the frame encoder takes it: the senses by name (the sensor fusion
# net) or one tensor (mid fusion's net, on the unimodal probabilities).
Frames = dict[str, torch.Tensor] | torch.Tensor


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


class TemporalNet(nn.Module):
    """A lift as a sequence over a frame encoder (``frame``: a sample's input to its class
    logits, that sample's own evidence). The scores after sample t read samples 1..t of its
    lift only (causal, so a prefix's scores are the verdict an online robot has at that
    time): the running mean of the evidence, plus a GRU's correction (``hidden`` units,
    ``layers`` deep; 0 units: none) that reads the evidence in time order, for what unfolds
    over the lift (the load building up, slosh, the grip settling). The GRU reads the
    evidence, not the frame's features: a few numbers per step leave it little room to
    memorise the training lifts. Its output layer starts at zero: untrained, it leaves the
    accumulated evidence (the report's log_prob rule) and learns only what improves on it."""

    def __init__(self, frame: nn.Module, *, num_classes: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.frame = frame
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

    def forward(self, batch: Frames, lift: torch.Tensor | None = None) -> torch.Tensor:
        """Class scores (N, C) of each row, from its lift's rows up to it; ``lift`` (N,): each
        row's lift id (a batch's lifts are runs of rows in time order; None: one lift)."""
        return self.outputs(batch, lift)[0]

    def outputs(
        self, batch: Frames, lift: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's scores (``forward``) and its own evidence: the frame encoder's class
        logits (N, C), from that row alone."""
        own = self.frame(batch)
        return self.sequence(own, lift), own

    def sequence(self, own: torch.Tensor, lift: torch.Tensor | None = None) -> torch.Tensor:
        """Each row's scores (``forward``) from the rows' own evidence ``own`` (N, C), the
        frame encoder's logits."""
        if lift is None:  # one lift, no padding: the path an exported model traces
            return self._scores(own.log_softmax(-1)[None])[0]
        lengths = lift_lengths(lift, len(own))
        evidence = pad_sequence(own.log_softmax(-1).split(lengths), batch_first=True)
        steps = torch.arange(1, evidence.shape[1] + 1, device=own.device)
        valid = steps[None, :] <= torch.tensor(lengths, device=own.device)[:, None]
        return self._scores(evidence)[valid]

    def step(
        self, batch: Frames, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One more sample of each of B lifts (``batch``: B rows): its scores, the same as
        ``forward``'s at that row of the lift, and the state after it. ``state``: from
        ``initial_state``, then what the last step returned: the evidence summed so far
        (B, C), the samples so far (B, 1), and the GRU's hidden state (layers, B, hidden)
        where there is a GRU. What a live robot runs, one sample at a time."""
        evidence = self.frame(batch).log_softmax(-1)
        total, count = state[0] + evidence, state[1] + 1
        scores = total / count
        if self.gru is None:
            return scores, (total, count)
        out, hidden = self.gru(evidence[:, None, :], state[2])
        return scores + self.correction(out[:, 0]), (total, count, hidden)

    def initial_state(self, lifts: int) -> tuple[torch.Tensor, ...]:
        """The state before a lift's first sample (``step``), for ``lifts`` lifts at once."""
        like = next(self.parameters())
        zeros = lambda *shape: torch.zeros(*shape, dtype=like.dtype, device=like.device)  # noqa: E731
        state = (zeros(lifts, self.num_classes), zeros(lifts, 1))
        if self.gru is None:
            return state
        return (*state, zeros(self.gru.num_layers, lifts, self.gru.hidden_size))

    def _scores(self, evidence: torch.Tensor) -> torch.Tensor:
        """The scores (B, T, C) of padded lifts' evidence (B, T, C): each step's reads the
        steps up to it (padding at a lift's end cannot reach its earlier steps)."""
        steps = torch.arange(1, evidence.shape[1] + 1, device=evidence.device)
        scores = evidence.cumsum(1) / steps[None, :, None].to(evidence.dtype)
        if self.gru is not None:
            scores = scores + self.correction(self.gru(evidence)[0])
        return scores


class TemporalFusionNet(TemporalNet):
    """The temporal strategy's net: its frame encoder is the sensor fusion net (an arm per
    sense over the raw senses, joined)."""

    def __init__(self, *, num_classes: int, hidden: int, layers: int, **frame) -> None:
        """``frame``: the frame encoder's keywords (``SensorFusionNet``'s: dims, images and
        its hyperparameters)."""
        # the frame encoder first: the initial weights follow the order of creation
        encoder = SensorFusionNet(num_classes=num_classes, **frame)
        super().__init__(encoder, num_classes=num_classes, hidden=hidden, layers=layers)


def build_temporal_fusion(**kwargs) -> TemporalFusionNet:
    """``TemporalFusionNet(**kwargs)``: every keyword of it, its hyperparameters without
    defaults."""
    return TemporalFusionNet(**kwargs)


def build_temporal_stacking(
    *, in_dim: int, num_classes: int, frame: list[int], hidden: int, layers: int
) -> TemporalNet:
    """The temporal mid fusion's net: its frame encoder is mid fusion's net (dense layers
    ``frame`` on the unimodal nets' concatenated probabilities, ``in_dim`` of them)."""
    return TemporalNet(
        build_mlp(in_dim=in_dim, num_classes=num_classes, hidden=frame),
        num_classes=num_classes,
        hidden=hidden,
        layers=layers,
    )

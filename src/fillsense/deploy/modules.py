"""A trained strategy's whole inference path after ingestion as one traceable module: the
cache values of each sense in, the normalisation (the run's statistics, as buffers), the
strategy's ``Inference`` (its nets with their temperatures, the fusion or the vote), the
class scores and prediction out. Its arguments are positional tensors in a fixed order
(``input_names``), what torch.export and torch.jit.trace take.

A frame kind (every kind but a sequential one) maps N samples to N predictions, each from
its own sample. A sequential kind (``strategy=temporal``) is exported as one step: one more
sample of each of B lifts and the state so far, giving the verdict so far and the next state;
a robot runs it once per sample."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fillsense.data.normalise import normalise
from fillsense.formats.batch_keys import present_key
from fillsense.strategies.inference import Inference


def present_name(sense: str) -> str:
    """The input name of a sense's presence mask, a bool (N,): False where its sensor failed
    (the sample's sense is then missing, as the run's strategy treats a missing sense)."""
    return f"present_{sense}"


class _Normalised(nn.Module):
    """Cache values to the network inputs of a batch (``normalise``, the training formula),
    with each sense's presence mask."""

    def __init__(
        self, senses: list[str], norm: dict[str, tuple[np.ndarray, np.ndarray]], images: set
    ) -> None:
        super().__init__()
        self.senses, self.images = list(senses), set(images)
        for i, m in enumerate(self.senses):
            mean, std = (torch.as_tensor(np.asarray(a), dtype=torch.float32) for a in norm[m])
            self.register_buffer(f"mean_{i}", mean)
            self.register_buffer(f"std_{i}", std)

    def batch(self, values: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        k = len(self.senses)
        raw, present = values[:k], values[k : 2 * k]
        out: dict[str, torch.Tensor] = {}
        for i, (m, x, p) in enumerate(zip(self.senses, raw, present, strict=True)):
            mean, std = getattr(self, f"mean_{i}"), getattr(self, f"std_{i}")
            out[m] = normalise(x, mean, std, m in self.images)
            out[present_key(m)] = p
        return out


class FramePath(_Normalised):
    """``forward(*senses, *masks) -> (scores, pred)``: scores (N, C) float32 (class
    probabilities, or a hard vote's vote shares), pred (N,) int64 (-1: undecided)."""

    def __init__(self, model: Inference, senses, norm, images) -> None:
        super().__init__(senses, norm, images)
        self.model = model

    def forward(self, *values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ev = self.model.evaluate(self.batch(values))
        return ev.scores, ev.pred


class StepPath(_Normalised):
    """``forward(*senses, *masks, *state) -> (scores, pred, *next_state)`` over B lifts, one
    sample each; ``state``: zeros before a lift's first sample (``initial_state``)."""

    def __init__(self, model: Inference, senses, norm, images) -> None:
        super().__init__(senses, norm, images)
        self.model = model

    def forward(self, *values: torch.Tensor) -> tuple[torch.Tensor, ...]:
        k = 2 * len(self.senses)
        ev, state = self.model.step(self.batch(values[:k]), tuple(values[k:]))
        return (ev.scores, ev.pred, *state)

    def initial_state(self, lifts: int) -> tuple[torch.Tensor, ...]:
        return self.model.initial_state(lifts)


STATE_NAMES = ("state_evidence", "state_samples", "state_hidden")
STATE_MEANING = {
    "state_evidence": "the class log-probabilities summed over the lift so far (B, C)",
    "state_samples": "the samples so far (B, 1)",
    "state_hidden": "the GRU's hidden state (layers, B, hidden)",
}

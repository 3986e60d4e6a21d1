"""A live verdict per lift: ``LiftClassifier`` takes one decoded message at a time (topic,
stamp, message), applies the run's ingestion under the causal rules (``ingest/causal.py``,
the same engine as ``data.causal=true`` ingestion), classifies each new sample, and gives the
running verdict on the lift by the per-lift rule of the report and predict
(``fillsense.verdicts``: the majority of the samples so far, or a sequential kind's own
verdict), and the class of the summed log-probabilities."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fillsense.deploy.export import ExportedModel, exportable, presence
from fillsense.deploy.inputs import resolve_inputs
from fillsense.ingest.causal import CausalIngest, Sample
from fillsense.ingest.config import IngestSettings
from fillsense.verdicts import LiftTally, verdict_name


@dataclass
class Verdict:
    """The running verdict after one more sample of the lift."""

    stamp_ns: int  # the new sample's (its lead sense's stamp)
    samples: int  # samples of this lift so far
    label: str | None  # the verdict by ``rule`` (None: undecided, ``fillsense.verdicts``)
    probability: float  # that class's mean probability over the samples (own: its own)
    rule: str  # "majority" or "own" (a sequential kind's), as the report's per-lift figure
    log_prob: str | None  # the class of the summed log-probabilities so far (None: a tie,
    # or scores that are no probabilities, a hard vote's)
    sample_label: str | None  # the new sample's own prediction (None: undecided)
    scores: np.ndarray  # the new sample's scores (C,)
    held: bool = True
    # each class's probability by ``rule`` so far (C,): its mean over the samples (majority),
    # the step's own (own); ``probability`` is the verdict's entry
    running: np.ndarray | None = None
    sample: Sample | None = None  # what the net was given (a camera's crop among its values)


class _TorchModel:
    """A trained run's path (``deploy.modules``) with ``ExportedModel``'s interface."""

    def __init__(self, run) -> None:
        self.path, _, _, self.sequential = exportable(run)
        self.senses = list(run.modalities)
        self.probabilities = bool(run.strategy.scores_are_probabilities)

    def _values(self, senses: dict, present: dict | None) -> list[torch.Tensor]:
        masks = presence(self.senses, len(senses[self.senses[0]]), present)
        arrays = [senses[m] for m in self.senses] + [masks[m] for m in self.senses]
        return [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]

    def __call__(self, senses: dict, present: dict | None = None):
        with torch.no_grad():
            scores, pred = self.path(*self._values(senses, present))
        return scores.numpy(), pred.numpy()

    def initial_state(self, lifts: int = 1) -> list[np.ndarray]:
        return [t.numpy() for t in self.path.initial_state(lifts)]

    def step(self, senses: dict, state: list[np.ndarray], present: dict | None = None):
        with torch.no_grad():
            out = self.path(*self._values(senses, present), *map(torch.from_numpy, state))
        scores, pred, *state = (t.numpy() for t in out)
        return scores, pred, state


def _causal(settings: IngestSettings) -> IngestSettings:
    return replace(settings, causal=True)


class LiftClassifier:
    """``feed(topic, stamp_ns, message)`` -> a ``Verdict`` for each sample that message
    completes; ``finish()`` at the end of the lift -> the rest; ``reset()`` starts a new lift.
    ``held``: whether the container is held at the last force message."""

    def __init__(self, model, settings: IngestSettings, boxes: dict, class_names) -> None:
        self.model, self.settings, self.boxes = model, _causal(settings), boxes
        self.class_names = list(class_names)
        self.sequential = bool(model.sequential)
        self.reset()

    @classmethod
    def from_run(cls, run, boxes=None, frame_size=None, *, fixed_box=None) -> LiftClassifier:
        """From a trained run (``rundir.load.load_run``) or its directory. ``boxes``: the
        annotations of ``deploy.inputs.resolve_inputs`` (none where the run reads no camera
        or its box source needs none); ``fixed_box`` [x, y, w, h]: a fixed box for every
        camera instead; ``frame_size``: a fixed box's frames (else their headers')."""
        from fillsense.rundir.load import load_run

        if isinstance(run, str | Path):
            run = load_run(Path(run))
        inputs = resolve_inputs(run, boxes, frame_size, fixed_box=fixed_box)
        return cls(_TorchModel(run), inputs.settings, inputs.boxes, run.class_names)

    @classmethod
    def from_export(cls, folder, boxes=None, frame_size=None, *, fixed_box=None) -> LiftClassifier:
        """From an export (``fillsense.export``): needs only its folder and onnxruntime or
        torch; ``boxes``, ``frame_size`` and ``fixed_box`` as ``from_run``'s."""
        model = ExportedModel(Path(folder))
        inputs = resolve_inputs(model.info, boxes, frame_size, fixed_box=fixed_box)
        return cls(model, inputs.settings, inputs.boxes, model.info["class_names"])

    @property
    def topics(self) -> list[str]:
        """The topics it reads."""
        return list(self.engine.topics)

    @property
    def held(self) -> bool:
        tracker = self.engine.tracker
        return True if tracker is None else bool(tracker.on and tracker.on[-1])

    @property
    def dropped(self) -> Counter:
        return self.engine.dropped

    def reset(self, recording: str = "live") -> None:
        self.engine = CausalIngest(self.settings, self.boxes, recording)
        self.state = self.model.initial_state(1) if self.sequential else None
        self.tally = LiftTally(
            len(self.class_names), with_probs=self.model.probabilities, sequential=self.sequential
        )
        self._scores = np.zeros(len(self.class_names))  # for each class's mean probability
        self.samples = 0

    def feed(self, topic: str, stamp_ns: int, message: Any) -> list[Verdict]:
        return [self._classify(s) for s in self.engine.push(topic, stamp_ns, message)]

    def finish(self) -> list[Verdict]:
        return [self._classify(s) for s in self.engine.finish()]

    def _classify(self, sample: Sample) -> Verdict:
        senses = {m: v[None] for m, v in sample.values.items()}
        if self.sequential:
            scores, pred, self.state = self.model.step(senses, self.state)
        else:
            scores, pred = self.model(senses)
        scores, pred = scores[0], int(pred[0])
        self._scores += scores
        v = self.tally.add(pred, scores[None]).verdicts()
        self.samples, best = v.samples, v.verdict
        running = scores if self.sequential else self._scores / v.samples
        probability = 0.0 if best is None else float(running[best])
        name = lambda c: verdict_name(c, self.class_names)  # noqa: E731
        return Verdict(
            stamp_ns=sample.lead_ns,
            samples=self.samples,
            label=name(best),
            probability=probability,
            rule=v.rule,
            log_prob=name(v.log_prob),
            sample_label=name(pred),
            scores=scores,
            held=self.held,
            running=running,
            sample=sample,
        )


__all__ = ["LiftClassifier", "Verdict"]

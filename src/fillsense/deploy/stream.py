"""A live verdict per lift: ``LiftClassifier`` takes one decoded message at a time (topic,
stamp, message), applies the run's ingestion under the causal rules (``ingest/causal.py``,
the same engine as ``data.causal=true`` ingestion), classifies each new sample, and gives the
running verdict on the lift by the per-lift rule of the report and predict
(``fillsense.verdicts``: the majority of the samples so far, or a sequential kind's own
verdict), and the class of the summed log-probabilities.

A topic silent for longer than ``timeout_s`` (by default three of the lead's sample periods,
by the stamps fed: ``ingest.causal.Silence``) holds up no sample: those waiting for it are
classified without its sense where the model reads another (the strategy's own handling of
a missing sense, as in robustness: ``presence``), else dropped and counted in ``dropped``;
``silences`` counts each topic's silences."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fillsense.deploy.export import SIDECAR, ExportedModel, exportable, presence
from fillsense.deploy.inputs import resolve_inputs
from fillsense.deploy.message_types import recorded_types, sidecar_types
from fillsense.ingest.causal import CausalIngest, Sample, Silence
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
    missing: tuple[str, ...] = ()  # the senses a silent topic left out of the new sample


class _TorchModel:
    """A trained run's path (``deploy.modules``) with ``ExportedModel``'s interface."""

    def __init__(self, run) -> None:
        self.path, _, _, self.sequential = exportable(run)
        self.senses = list(run.modalities)
        self.dims = {m: tuple(run.info["dims"][m]) for m in self.senses}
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

    def __init__(
        self, model, settings: IngestSettings, boxes: dict, class_names, timeout_s=None
    ) -> None:
        """``timeout_s``: how long a topic may be silent (None: three lead periods)."""
        self.model, self.settings, self.boxes = model, _causal(settings), boxes
        self.class_names = list(class_names)
        self.sequential = bool(model.sequential)
        self.silence = Silence(seconds=timeout_s, may_miss=self._may_miss)
        self._types = self._no_types  # each topic's message type: from_run's or from_export's
        self.reset()

    @classmethod
    def from_run(
        cls, run, boxes=None, frame_size=None, timeout_s=None, *, fixed_box=None
    ) -> LiftClassifier:
        """From a trained run (``rundir.load.load_run``) or its directory. ``boxes``: the
        annotations of ``deploy.inputs.resolve_inputs`` (none where the run reads no camera
        or its box source needs none); ``fixed_box`` [x, y, w, h]: a fixed box for every
        camera instead; ``frame_size``: a fixed box's frames (else their headers')."""
        from fillsense.rundir.load import load_run

        if isinstance(run, str | Path):
            run = load_run(Path(run))
        inputs = resolve_inputs(run, boxes, frame_size, fixed_box=fixed_box)
        out = cls(_TorchModel(run), inputs.settings, inputs.boxes, run.class_names, timeout_s)
        # a run records no message types: its dataset's bags do (the export's sidecar
        # copies them from there too), read when asked, as the cache key needs none
        dataset = Path(str(run.cfg.data.dataset_dir))
        out._types = lambda: recorded_types(dataset, out.topics, f"the run {run.path}")
        return out

    @classmethod
    def from_export(
        cls, folder, boxes=None, frame_size=None, timeout_s=None, *, fixed_box=None
    ) -> LiftClassifier:
        """From an export (``fillsense.export``): needs only its folder and onnxruntime or
        torch; ``boxes``, ``frame_size``, ``timeout_s`` and ``fixed_box`` as ``from_run``'s."""
        model = ExportedModel(Path(folder))
        inputs = resolve_inputs(model.info, boxes, frame_size, fixed_box=fixed_box)
        out = cls(model, inputs.settings, inputs.boxes, model.info["class_names"], timeout_s)
        out._types = lambda: sidecar_types(model.info, out.topics, Path(folder))
        return out

    @classmethod
    def from_folder(
        cls, folder, boxes=None, frame_size=None, timeout_s=None, *, fixed_box=None
    ) -> LiftClassifier:
        """From an export folder, else a run directory."""
        folder = Path(folder)
        export = (folder / SIDECAR).exists() and not (folder / "metrics.json").exists()
        make = cls.from_export if export else cls.from_run
        return make(folder, boxes, frame_size, timeout_s, fixed_box=fixed_box)

    @staticmethod
    def _no_types() -> dict[str, str]:
        raise ValueError(
            "a LiftClassifier made from its parts knows no message types: make it with "
            "from_run or from_export (a run's dataset's bags, or an export's sidecar, say them)"
        )

    def message_types(self) -> dict[str, str]:
        """``pkg/msg/Type`` of each topic it reads: an export's sidecar's, or the schemas of
        a run's dataset's bags."""
        return self._types()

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

    @property
    def silences(self) -> Counter:
        """Each topic's silences in this lift (``silent``: those silent now)."""
        return self.engine.silences

    @property
    def silent(self) -> set[str]:
        return self.engine.silent

    def _may_miss(self, senses: frozenset[str]) -> bool:
        """Whether a sample may go without ``senses``: those the model does not read, or
        some of them where it reads another (a unimodal model cannot answer without it)."""
        read = set(senses) & set(self.model.senses)
        return not read or len(read) < len(self.model.senses)

    def reset(self, recording: str = "live") -> None:
        self.engine = CausalIngest(self.settings, self.boxes, recording, silence=self.silence)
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
        present, missing = None, []
        if sample.missing and (missing := [m for m in self.model.senses if m in sample.missing]):
            # a missing sense's values are never read: its presence mask says so
            for m in missing:
                dtype = np.uint8 if len(self.model.dims[m]) == 3 else np.float32
                senses[m] = np.zeros((1, *self.model.dims[m]), dtype)
            present = {m: np.array([m not in missing]) for m in self.model.senses}
        if self.sequential:
            scores, pred, self.state = self.model.step(senses, self.state, present)
        else:
            scores, pred = self.model(senses, present)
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
            missing=tuple(missing),
        )


__all__ = ["LiftClassifier", "Verdict"]

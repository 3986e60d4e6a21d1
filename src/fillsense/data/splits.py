"""The split methods (``data.split.method``), one ``Splitter`` each: what a method holds out
whole (its units: samples, recordings) and how it deals them. Every consumer asks the
splitter of its data for the outer train/validation split, the inner sets and folds of model
selection and the folds of cross-fit stacking; none branches on the method's name. A new
method is one subclass here, registered with ``register_splitter`` (docs: architecture)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from fillsense.ingest import DataConfigError


class SplitError(DataConfigError):
    """A split that cannot be made on these rows; says what to do."""


class Splitter(ABC):
    """The split rule of one method over a cache's rows (``recordings``, ``labels``: one per
    row). Every result is cache row indices, sorted."""

    method: ClassVar[str]
    unit: ClassVar[str]  # what is held out whole, as a message names it: "sample", "recording"
    # whether the frames of one lift stay on one side (per-lift figures mean something)
    keeps_lifts_whole: ClassVar[bool]

    def __init__(self, recordings: np.ndarray, labels: np.ndarray, class_names: list[str]):
        self.recordings, self.labels = np.asarray(recordings), np.asarray(labels)
        self.class_names = list(class_names)

    @abstractmethod
    def units(self, rows: np.ndarray) -> np.ndarray:
        """The unit of each of ``rows`` (rows of one unit always go to the same side)."""

    @abstractmethod
    def _holdout(self, rows: np.ndarray, fraction: float, seed: int) -> np.ndarray:
        """The positions in ``rows`` of the held-out part."""

    def holdout(
        self, rows: np.ndarray, fraction: float, seed: int, what: str = "split"
    ) -> tuple[np.ndarray, np.ndarray]:
        """(kept rows, held-out rows): about ``fraction`` of ``rows`` held out by this rule
        (the outer validation split of all rows, or an inner set of the training rows)."""
        if not 0 < fraction < 1:
            raise SplitError(f"a held-out fraction must be in (0, 1), got {fraction}")
        rows = np.asarray(rows)
        held = np.zeros(len(rows), bool)
        held[self._holdout(rows, fraction, seed)] = True
        if held.all() or not held.any():
            raise SplitError(
                f"the {what} by {self.method} of {len(rows)} samples left an empty side (a "
                f"class needs >= 2 {self.unit}s to give one to it); use more recordings, "
                "unimodal=paper (fixed epochs, no selection) or data.split.method=sample"
            )
        return rows[~held], rows[held]

    def folds(self, rows: np.ndarray, k: int, seed: int, knob: str) -> list[np.ndarray]:
        """k folds of ``rows`` (each held out once), stratified by class as the outer split
        is: each class's units dealt round the folds in turn, so that a fold misses a class
        only when the class has fewer than k units. ``knob``: the key that sets k."""
        rows = np.asarray(rows)
        of_row = self.units(rows)
        units, first = np.unique(of_row, return_index=True)
        if len(units) < k:
            raise SplitError(
                f"{knob}={k} needs at least {k} training {self.unit}s, there are "
                f"{len(units)}; lower {knob}"
            )
        unit_labels = self.labels[rows][first]
        rng = np.random.default_rng(seed)
        fold_of = np.empty(len(units), int)
        start = 0  # where the next class starts dealing: the folds stay even in size
        for c in np.unique(unit_labels):
            members = rng.permutation(np.flatnonzero(unit_labels == c))
            fold_of[members] = (start + np.arange(len(members))) % k
            start = (start + len(members)) % k
        return [rows[np.isin(of_row, units[fold_of == f])] for f in range(k)]

    def unit_counts(self, rows: np.ndarray) -> np.ndarray:
        """How many units of each class ``rows`` hold."""
        _, first = np.unique(self.units(np.asarray(rows)), return_index=True)
        return np.bincount(self.labels[rows][first], minlength=len(self.class_names))


class SampleSplit(Splitter):
    """The paper's random split over samples (kept for reproduction: frames of one lift land
    on both sides)."""

    method, unit, keeps_lifts_whole = "sample", "sample", False

    def units(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(rows)

    def _holdout(self, rows: np.ndarray, fraction: float, seed: int) -> np.ndarray:
        return np.random.default_rng(seed).permutation(len(rows))[
            : int(round(fraction * len(rows)))
        ]


class RecordingSplit(Splitter):
    """Whole recordings (lifts) to one side, stratified by class: neighbouring frames of one
    lift never sit on both sides. Each class with >= 2 recordings gives at least one."""

    method, unit, keeps_lifts_whole = "recording", "recording", True

    def units(self, rows: np.ndarray) -> np.ndarray:
        return self.recordings[np.asarray(rows)]

    def _holdout(self, rows: np.ndarray, fraction: float, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        recordings, labels = self.recordings[rows], self.labels[rows]
        held: set[str] = set()
        for label in np.unique(labels):
            recs = np.unique(recordings[labels == label])
            if len(recs) < 2:
                continue
            n = min(len(recs) - 1, max(1, int(round(fraction * len(recs)))))
            held.update(rng.permutation(recs)[:n].tolist())
        return np.flatnonzero(np.isin(recordings, list(held)))


SPLITTERS: dict[str, type[Splitter]] = {}


def register_splitter(cls: type[Splitter]) -> type[Splitter]:
    """Make ``cls`` the splitter of ``data.split.method=<cls.method>``."""
    SPLITTERS[cls.method] = cls
    return cls


for _cls in (SampleSplit, RecordingSplit):
    register_splitter(_cls)


def splitter_class(method: str) -> type[Splitter]:
    if method not in SPLITTERS:
        raise SplitError(f"data.split.method must be one of {sorted(SPLITTERS)}, got {method!r}")
    return SPLITTERS[method]

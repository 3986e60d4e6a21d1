"""Train/validation splits that depend only on the dataset and the seed."""

from __future__ import annotations

import numpy as np


def recording_split(
    recordings: np.ndarray, labels: np.ndarray, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Whole recordings go to one side, stratified by class: neighbouring frames of one lift
    never sit on both sides. Each class with >= 2 recordings gives at least one to val."""
    rng = np.random.default_rng(seed)
    val_recs: set[str] = set()
    for label in np.unique(labels):
        recs = np.unique(recordings[labels == label])
        if len(recs) < 2:
            continue
        n_val = min(len(recs) - 1, max(1, int(round(val_fraction * len(recs)))))
        val_recs.update(rng.permutation(recs)[:n_val].tolist())
    is_val = np.isin(recordings, list(val_recs))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def sample_split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's random split over samples (kept for reproduction; leaks across a lift)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = int(round(val_fraction * n))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])

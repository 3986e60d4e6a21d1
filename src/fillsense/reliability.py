"""Reliability bins (per confidence bin: count, summed confidence, correct count) read without
torch: the ECE of bins summed over runs, and the floors a measured ECE is read against (for
independent samples, and for samples whose errors come a whole lift at a time), with a lift
bootstrap of it."""

from __future__ import annotations

import math

import numpy as np

RELIABILITY_KEYS = ("count", "confidence_sum", "correct")
N_BINS = 15  # confidence bins of the ECE and of the reliability diagram


def ece_floor(count: list[int], confidence_sum: list[float]) -> float:
    """The ECE that a perfectly calibrated predictor with these bins shows on average, as an
    ECE is never 0 on finite samples. In a bin of n samples at mean confidence p a calibrated
    predictor's correct count is at most as spread as Binomial(n, p) (as spread where the
    bin's confidences are equal), and the ECE adds |correct / n - p| weighted by n / N: with
    300 samples this is about 0.07, with 1000 about 0.04."""
    total = int(sum(count))
    if total == 0:
        return float("nan")
    floor = 0.0
    for n, s in zip(count, confidence_sum, strict=True):
        n = int(n)
        p = min(max(float(s) / n, 0.0), 1.0) if n else 0.0
        if n == 0 or p in (0.0, 1.0):
            continue  # no samples, or no spread
        k = np.arange(n + 1)
        log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, n + 1)))])  # log k!
        log_pmf = (
            log_fact[n] - log_fact - log_fact[::-1] + k * math.log(p) + (n - k) * math.log1p(-p)
        )
        floor += float(np.sum(np.exp(log_pmf) * np.abs(k / n - p))) * n / total
    return floor


def pooled_ece(count: list[float], confidence_sum: list[float], correct: list[float]) -> float:
    """The ECE of reliability bins (summed over runs: their samples pooled)."""
    gaps = np.abs(np.asarray(correct, float) - np.asarray(confidence_sum, float))
    return float(gaps.sum() / max(float(np.sum(count)), 1.0))


def bins_of(confidence: np.ndarray, correct: np.ndarray) -> dict[str, np.ndarray]:
    """Reliability bins of per-sample confidences and correctness (``RELIABILITY_KEYS``).
    Bin i holds confidences in (i/N, (i+1)/N], computed in the confidences' own dtype
    (torchmetrics closes its bins on the left instead: only a confidence exactly on a bin edge
    falls elsewhere)."""
    confidence = np.asarray(confidence)
    idx = np.clip(np.ceil(confidence * N_BINS).astype(int) - 1, 0, N_BINS - 1)
    return {
        "count": np.bincount(idx, minlength=N_BINS),
        "confidence_sum": np.bincount(idx, confidence.astype(np.float64), N_BINS),
        "correct": np.bincount(idx, np.asarray(correct, np.float64), N_BINS),
    }


def ece_of(confidence: np.ndarray, correct: np.ndarray) -> float:
    """The ECE of per-sample confidences and correctness, in the bins of ``bins_of``."""
    if len(confidence) == 0:
        return float("nan")
    bins = bins_of(confidence, correct)
    return pooled_ece(*(bins[k] for k in RELIABILITY_KEYS))


def lift_wise_floor(
    confidence: np.ndarray, lifts: np.ndarray, draws: int = 200, seed: int = 0
) -> float:
    """The ECE that a perfectly calibrated predictor shows on average when the frames of one
    lift are right or wrong together: each lift draws one uniform u, a frame of confidence p
    is right when u < p (so right with probability p, frame by frame). ``ece_floor`` assumes
    independent samples, the least a floor can be; this is the most, where a net's errors
    come a whole lift at a time (as with lifts held out)."""
    confidence = np.asarray(confidence, float)
    _, lift = np.unique(np.asarray(lifts), return_inverse=True)
    rng = np.random.default_rng(seed)
    n_lifts = int(lift.max()) + 1 if len(lift) else 0
    return float(
        np.mean([ece_of(confidence, rng.random(n_lifts)[lift] < confidence) for _ in range(draws)])
    )


def lift_bootstrap(
    confidence: np.ndarray,
    correct: np.ndarray,
    lifts: np.ndarray,
    draws: int = 500,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """A ``level`` interval of the ECE over lifts drawn with replacement, a cluster bootstrap:
    all frames of a drawn lift together, and a lift is what ``lifts`` names one (the report
    names physical recordings, so a recording that several seeds validate on is drawn with
    all their frames at once): what the measured ECE could have been on other lifts."""
    confidence, correct = np.asarray(confidence, float), np.asarray(correct, float)
    _, lift = np.unique(np.asarray(lifts), return_inverse=True)
    order = np.argsort(lift, kind="stable")
    starts = np.searchsorted(lift[order], np.arange(int(lift.max()) + 1))
    groups = np.split(order, starts[1:])
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(draws):
        pick = np.concatenate([groups[i] for i in rng.integers(0, len(groups), len(groups))])
        values.append(ece_of(confidence[pick], correct[pick]))
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)

"""Reliability bins (per confidence bin: count, summed confidence, correct count) read without
torch: the ECE of bins summed over runs, and the floor a measured ECE is read against."""

from __future__ import annotations

import math

import numpy as np

RELIABILITY_KEYS = ("count", "confidence_sum", "correct")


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

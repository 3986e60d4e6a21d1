"""When is the container held? From fingertip force, from the manifest, or always."""

from __future__ import annotations

import numpy as np

from fillsense.ingest.data_config import HeldConfig


def force_windows(t_ns: np.ndarray, values: np.ndarray, h: HeldConfig) -> list[tuple[int, int]]:
    """Held windows (start_ns, end_ns) from a force stream ``values`` (n, d) at ``t_ns``.

    Each channel's zero is the median of the first and of the last ``baseline_s`` (the hand is
    open there), linear in between so slow drift cancels; contact is where the magnitude of the
    zeroed vector, averaged over ``smooth_s``, rises above ``on_threshold`` until it falls
    below ``off_threshold``, kept if it lasts ``min_duration_s``.
    """
    if len(t_ns) < 2:
        return []
    t = (t_ns - t_ns[0]) / 1e9
    span = t[-1]
    base_n = max(1, int(np.searchsorted(t, h.baseline_s)))
    end_n = max(1, len(t) - int(np.searchsorted(t, span - h.baseline_s)))
    b0 = np.median(values[:base_n], axis=0)
    b1 = np.median(values[-end_n:], axis=0)
    frac = (t / span)[:, None] if span > 0 else np.zeros((len(t), 1))
    zeroed = values - (b0 + frac * (b1 - b0))
    # A moving mean over smooth_s keeps per-sample sensor noise from toggling the state.
    k = max(1, int(round(h.smooth_s / max(np.median(np.diff(t)), 1e-9))))
    if k > 1:
        csum = np.vstack([np.zeros((1, zeroed.shape[1])), np.cumsum(zeroed, axis=0)])
        lo = np.clip(np.arange(len(t)) - k // 2, 0, len(t))
        hi = np.clip(lo + k, 0, len(t))
        zeroed = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
    magnitude = np.linalg.norm(zeroed, axis=1)
    windows, start, on = [], 0, False
    for i, m in enumerate(magnitude):
        if not on and m > h.on_threshold:
            on, start = True, i
        elif on and m < h.off_threshold:
            on = False
            windows.append((start, i - 1))
    if on:
        windows.append((start, len(t) - 1))
    min_ns = h.min_duration_s * 1e9
    return [(int(t_ns[a]), int(t_ns[b])) for a, b in windows if t_ns[b] - t_ns[a] >= min_ns]


def inside(t_ns: np.ndarray, windows: list[tuple[int, int]]) -> np.ndarray:
    keep = np.zeros(len(t_ns), bool)
    for a, b in windows:
        keep |= (t_ns >= a) & (t_ns <= b)
    return keep

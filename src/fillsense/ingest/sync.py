"""Pair every lead sample with the nearest sample of each other stream, each used once."""

from __future__ import annotations

import numpy as np


def match_nearest(lead_ns: np.ndarray, other_ns: np.ndarray, slop_ns: float) -> np.ndarray:
    """Index into ``other_ns`` (sorted) for each lead sample, -1 where none lies within
    ``slop_ns``. Pairs are taken closest first, so when two lead samples want the same partner
    the nearer one gets it and the other takes its next-nearest free neighbour, if close."""
    out = np.full(len(lead_ns), -1, np.int64)
    if len(other_ns) == 0 or len(lead_ns) == 0:
        return out
    pos = np.searchsorted(other_ns, lead_ns)
    cand_i, cand_j = [], []
    for off in (-2, -1, 0, 1):
        j = pos + off
        ok = (j >= 0) & (j < len(other_ns))
        cand_i.append(np.flatnonzero(ok))
        cand_j.append(j[ok])
    ci, cj = np.concatenate(cand_i), np.concatenate(cand_j)
    dist = np.abs(other_ns[cj] - lead_ns[ci])
    close = dist <= slop_ns
    ci, cj, dist = ci[close], cj[close], dist[close]
    used = np.zeros(len(other_ns), bool)
    for k in np.argsort(dist, kind="stable"):
        i, j = ci[k], cj[k]
        if out[i] < 0 and not used[j]:
            out[i], used[j] = j, True
    return out


def window_mean(
    values: np.ndarray, t_ns: np.ndarray, centre_ns: np.ndarray, window_ns: float
) -> np.ndarray:
    """Mean of ``values`` over ``centre +- window`` for each centre (at least the sample
    nearest the centre, which the caller matched)."""
    lo = np.searchsorted(t_ns, centre_ns - window_ns, side="left")
    hi = np.searchsorted(t_ns, centre_ns + window_ns, side="right")
    csum = np.vstack([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
    count = np.maximum(hi - lo, 1)
    return (csum[hi] - csum[lo]) / count[:, None]

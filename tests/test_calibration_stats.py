"""What a measured ECE is read against (issue #22): the expected ECE of a calibrated predictor
and its 5th-95th percentile band, for independent samples and a lift at a time; the report's
verdicts per run and on the mean per-run ECE; the lift bootstrap over physical recordings;
the calibration table's groups."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fillsense.reliability import bins_of, ece_of, lift_bootstrap

MC_DRAWS = 4000


def _confidences(rng: np.random.Generator, n: int, classes: int = 7) -> np.ndarray:
    """The top-class probabilities of random softmax outputs (spread over most bins)."""
    logits = 1.5 * rng.standard_normal((n, classes))
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    return probs.max(1)


def _check_band(band, mc: np.ndarray) -> None:
    """``band`` against the ECEs of calibrated draws ``mc``: its percentiles within a quarter
    of the draws' spread (a quantile of 4000 draws is known to about 0.03 of it, the band's
    own 2000 draws to 0.05), its expectation their mean, and 95 % of the draws at or below
    its top (2.5/97.5 % or 10/90 % quantiles would be off by more than these margins)."""
    tol = 0.25 * mc.std()
    lo, hi = np.quantile(mc, [0.05, 0.95])
    assert band.low == pytest.approx(lo, abs=tol) and band.high == pytest.approx(hi, abs=tol)
    assert band.expected == pytest.approx(mc.mean(), abs=0.1 * mc.std())
    assert np.mean(mc <= band.high) == pytest.approx(0.95, abs=0.015)
    # an expectation, no bound: about half of the calibrated draws fall below it
    assert 0.4 < np.mean(mc < band.expected) < 0.6


def _over_the_band(conf, band, draw, over: float, rng, times: int = 400) -> float:
    """The share of draws in which a predictor right with probability ``conf - over``
    (``over`` points over-confident) has an ECE over ``band``."""
    return float(np.mean([not band.holds(ece_of(conf, draw(conf - over))) for _ in range(times)]))


def _bins(p: list[float], n: list[int], correct: list[float]) -> dict[str, list]:
    """Reliability bins of ``n[i]`` samples at confidence ``p[i]`` (15 bins, as runs store)."""
    out = {"count": [0] * 15, "confidence_sum": [0.0] * 15, "correct": [0.0] * 15}
    for pi, ni, ci in zip(p, n, correct, strict=True):
        i = int(np.ceil(pi * 15)) - 1
        out["count"][i] += ni
        out["confidence_sum"][i] += pi * ni
        out["correct"][i] += ci
    return out


def _run(
    root: Path,
    name: str,
    bins: dict,
    *,
    strategy: str = "tactile",
    modalities: tuple[str, ...] = ("tactile",),
    seed: int = 0,
    split: str = "recording",
    frames: list[tuple[str, bool, float]] | None = None,
) -> dict:
    """A run's metrics as the report reads them, with predictions.csv where ``frames`` (the
    recording, whether right and the confidence of each validation sample) are given."""
    d = root / name
    d.mkdir(parents=True)
    if frames is not None:
        rows = [
            f"{i},{rec},{i},a,{'a' if right else 'b'},{conf:.6f}"
            for i, (rec, right, conf) in enumerate(frames)
        ]
        (d / "predictions.csv").write_text(
            "index,recording,stamp_ns,label,pred,confidence\n" + "\n".join(rows) + "\n"
        )
    count = np.asarray(bins["count"], float)
    return {
        "run_dir": name,
        "path": d,
        "strategy": strategy,
        "modalities": list(modalities),
        "seed": seed,
        "split": split,
        "config": {"seed": seed, "data.split.method": split},
        "class_names": ["a", "b"],
        "accuracy": float(np.sum(bins["correct"]) / count.sum()),
        "per_class_accuracy": {"a": 0.5, "b": 0.5},
        "confusion_matrix": [[1, 1], [1, 1]],
        "undecided_rate": None,
        # not what the report judges: it reads each run's ECE off the bins its band is for
        "ece": 0.0,
        "nll": 1.0,
        "reliability": bins,
        "modality_calibration": {},
    }


P, N = [0.45, 0.55, 0.65, 0.75], [75, 75, 75, 75]  # one run's 300 samples in four bins


def _gapped(gap: float) -> dict:
    """Bins whose accuracy is the confidence plus ``gap`` in every bin."""
    return _bins(P, N, [round((p + gap) * n) for p, n in zip(P, N, strict=True)])


def _lift_frames(right_lifts: int, lifts: int = 14, frames: int = 21, conf: float = 0.7):
    return [(f"lift{i}", i < right_lifts, conf) for i in range(lifts) for _ in range(frames)]


def test_the_lift_bootstrap_draws_physical_recordings_with_all_their_runs_frames(tmp_path):
    """Five seeds validated on the same 12 recordings, each recording right or wrong in every
    run alike (the recording effect dominates): the interval is the cluster bootstrap over the
    12 recordings, computed here directly, and far wider than resampling the 60 (run,
    recording) pairs as if they were independent."""
    from fillsense.report import calibration_summary

    rng = np.random.default_rng(5)
    # as predictions.csv writes them (6 decimals)
    conf = {f"rec{i}": round(float(c), 6) for i, c in enumerate(rng.uniform(0.55, 0.9, 12))}
    right = {rec: i % 3 == 0 for i, rec in enumerate(conf)}  # 4 of 12 recordings right
    runs, every = [], []
    for seed in range(5):
        frames = [(rec, right[rec], conf[rec]) for rec in conf for _ in range(10)]
        every += [(f"s{seed}", *f) for f in frames]
        c, k = np.array([f[2] for f in frames]), np.array([f[1] for f in frames])
        bins = {key: list(v) for key, v in bins_of(c, k).items()}
        runs.append(_run(tmp_path, f"s{seed}", bins, seed=seed, frames=frames))
    (summary,) = calibration_summary(runs)
    lo, hi = summary["lift_interval"]
    confidence = np.array([f[3] for f in every])
    correct = np.array([f[2] for f in every], float)
    recordings = np.array([f[1] for f in every])
    # the cluster bootstrap, written out: each draw takes 12 recordings with replacement, each
    # with its frames of all five runs
    names = np.unique(recordings)
    draw = np.random.default_rng(0)
    values = []
    for _ in range(500):
        pick = np.concatenate(
            [np.flatnonzero(recordings == names[i]) for i in draw.integers(0, 12, 12)]
        )
        values.append(ece_of(confidence[pick], correct[pick]))
    assert (lo, hi) == pytest.approx(tuple(np.quantile(values, [0.025, 0.975])), abs=1e-12)
    pairs = np.array([f"{f[0]}/{f[1]}" for f in every])
    p_lo, p_hi = lift_bootstrap(confidence, correct, pairs)
    assert hi - lo > 1.6 * (p_hi - p_lo)


def test_the_calibration_table_keeps_senses_apart_as_the_accuracy_table_does(tmp_path):
    """``strategy=unimodal`` on tactile and on proprioception: two calibration rows, as the
    accuracy table has; the calibration groups are the accuracy table's."""
    from fillsense.report import calibration_summary, summarise

    bins = _gapped(0.0)
    runs = [
        _run(tmp_path, f"{sense}/{seed}", bins, strategy="unimodal", modalities=(sense,), seed=seed)
        for sense in ("tactile", "proprio")
        for seed in (0, 1)
    ]
    runs += [
        _run(
            tmp_path,
            f"soft/{seed}",
            bins,
            strategy="soft_vote",
            modalities=("proprio", "tactile"),
            seed=seed,
        )
        for seed in (0, 1)
    ]
    summary = calibration_summary(runs)
    keys = [(c["strategy"], c["modalities"], c["variant"], c["split"]) for c in summary]
    rows, _ = summarise(runs)
    assert sorted(keys) == sorted(
        (r["strategy"], r["modalities"], r["variant"], r["split"]) for r in rows
    )
    assert {(c["strategy"], c["modalities"]) for c in summary} == {
        ("unimodal", "tactile"),
        ("unimodal", "proprio"),
        ("soft_vote", "proprio+tactile"),
    }
    assert all(c["n_runs"] == 2 for c in summary)

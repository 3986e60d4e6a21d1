"""What a measured ECE is read against (issue #22): the expected ECE of a calibrated predictor
and its 5th-95th percentile band, for independent samples and a lift at a time; the report's
verdicts per run and on the mean per-run ECE; the lift bootstrap over physical recordings;
the calibration table's groups."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from fillsense.utils.reliability import bins_of, ece_of, lift_bootstrap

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


@pytest.mark.parametrize("n", [300, 1000])
def test_the_band_is_where_a_calibrated_predictors_ece_falls(n):
    """Correctness drawn from each sample's confidence (calibrated by construction): the ECEs
    of many such draws have the band's percentiles, which the band gets from the bins alone."""
    from fillsense.utils.reliability import calibrated_ece

    rng = np.random.default_rng(3)
    conf = _confidences(rng, n)
    bins = bins_of(conf, np.zeros(n))
    band = calibrated_ece(bins["count"], bins["confidence_sum"])
    mc = np.array([ece_of(conf, rng.random(n) < conf) for _ in range(MC_DRAWS)])
    _check_band(band, mc)
    assert band.holds(band.high) and not band.holds(band.high + 1e-9)


def test_the_lift_wise_band_is_where_a_calibrated_predictor_erring_a_lift_at_a_time_falls():
    """Frames of a lift right or wrong together (one uniform per lift), calibrated frame by
    frame: the ECEs of such draws have the lift-wise band's percentiles, which lie far above
    the independent samples' band of the same confidences."""
    from fillsense.utils.reliability import calibrated_ece, lift_wise_calibrated_ece

    rng = np.random.default_rng(1)
    lifts = np.repeat(np.arange(40), 25)  # 40 lifts of 25 frames
    conf = np.clip(rng.uniform(0.3, 0.9, 40)[lifts] + rng.normal(0, 0.03, len(lifts)), 0, 1)
    band = lift_wise_calibrated_ece(conf, lifts)
    mc = np.array([ece_of(conf, rng.random(40)[lifts] < conf) for _ in range(MC_DRAWS)])
    _check_band(band, mc)
    bins = bins_of(conf, np.zeros(len(conf)))
    independent = calibrated_ece(bins["count"], bins["confidence_sum"])
    assert band.low > independent.high


def _over_the_band(conf, band, draw, over: float, rng, times: int = 400) -> float:
    """The share of draws in which a predictor right with probability ``conf - over``
    (``over`` points over-confident) has an ECE over ``band``."""
    return float(np.mean([not band.holds(ece_of(conf, draw(conf - over))) for _ in range(times)]))


def test_an_over_confident_predictor_is_over_the_band_where_the_samples_can_tell():
    """5 points over-confident on independent samples: over the band in most draws on 2000
    samples, in few on one run's 300 (a calibrated predictor's ECE spreads as wide there).
    8 points over-confident erring a lift at a time: over the lift-wise band in most draws on
    1000 lifts of 3 frames, in few on 40 lifts of 25 frames (as many frames)."""
    from fillsense.utils.reliability import calibrated_ece, lift_wise_calibrated_ece

    rng = np.random.default_rng(7)
    share = {}
    for n in (300, 2000):
        conf = np.clip(_confidences(rng, n), 0.06, 1)  # right with probability conf - 0.05 >= 0
        bins = bins_of(conf, np.zeros(n))
        band = calibrated_ece(bins["count"], bins["confidence_sum"])
        share[n] = _over_the_band(conf, band, lambda p, n=n: rng.random(n) < p, 0.05, rng)
    assert share[2000] > 0.85 and share[300] < 0.5
    for n_lifts, frames in ((1000, 3), (40, 25)):
        lifts = np.repeat(np.arange(n_lifts), frames)
        conf = np.clip(
            rng.uniform(0.3, 0.95, n_lifts)[lifts] + rng.normal(0, 0.03, len(lifts)), 0.1, 1
        )
        band = lift_wise_calibrated_ece(conf, lifts)

        def draw(p, n_lifts=n_lifts, lifts=lifts):
            return rng.random(n_lifts)[lifts] < p

        share[n_lifts] = _over_the_band(conf, band, draw, 0.08, rng, times=200)
    assert share[1000] > 0.85 and share[40] < 0.5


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


def test_the_report_judges_each_run_and_the_mean_per_run_ece_against_the_band(tmp_path):
    """Calibrated runs are judged calibrated; runs 15 points over-confident are not; runs
    12 points over- and under-confident in turn are not either, though their errors cancel
    in the pooled bins (the pooled ECE, shown beside, is never above the mean per-run ECE).
    The mean's band is that of the mean of independent calibrated runs: narrower than one
    run's."""
    from fillsense.reporting.calibration import calibration_summary

    runs = []
    for seed in range(4):
        runs.append(_run(tmp_path, f"good/{seed}", _gapped(0.0), seed=seed))
        runs.append(_run(tmp_path, f"over/{seed}", _gapped(-0.15), seed=seed, strategy="proprio"))
        runs.append(
            _run(
                tmp_path,
                f"swing/{seed}",
                _gapped(0.12 if seed % 2 else -0.12),
                seed=seed,
                strategy="vision",
            )
        )
    summary = {c["strategy"]: c for c in calibration_summary(runs)}
    good, over, swing = summary["tactile"], summary["proprio"], summary["vision"]
    assert good["verdict"] == "calibrated" and good["runs_calibrated"] == 4
    assert over["verdict"] == "miscalibrated" and over["runs_calibrated"] == 0
    assert over["ece"] == pytest.approx(0.15, abs=0.005)
    assert swing["verdict"] == "miscalibrated" and swing["runs_calibrated"] == 0
    assert swing["ece"] == pytest.approx(0.12, abs=0.005) and swing["pooled_ece"] < 0.005
    for c in summary.values():
        assert c["pooled_ece"] <= c["ece"] + 1e-12 and c["n_samples"] == 1200
        assert c["lift_wise"] is None and c["runs_calibrated_lift_wise"] is None
    one_run = good["runs"][0]["calibrated"]
    assert good["calibrated"].high < one_run.high
    # the mean of four independent calibrated runs' ECEs, drawn here
    rng = np.random.default_rng(11)
    count = np.asarray(good["runs"][0]["bins"]["count"], np.int64)
    conf_sum = np.asarray(good["runs"][0]["bins"]["confidence_sum"], float)
    p = np.divide(conf_sum, count, out=np.zeros(15), where=count > 0)
    mc = np.mean(
        [np.abs(rng.binomial(count, p, (MC_DRAWS, 15)) - conf_sum).sum(1) / 300 for _ in range(4)],
        axis=0,
    )
    _check_band(good["calibrated"], mc)


def _lift_frames(right_lifts: int, lifts: int = 14, frames: int = 21, conf: float = 0.7):
    return [(f"lift{i}", i < right_lifts, conf) for i in range(lifts) for _ in range(frames)]


def test_a_run_erring_a_lift_at_a_time_is_inside_the_lift_wise_band_only(tmp_path):
    """14 lifts at confidence 0.7, 8 of them right: an ECE of 0.13, far over what 294
    independent samples allow, well inside what 14 lifts allow."""
    from fillsense.reporting.calibration import (
        calibration_md,
        calibration_summary,
        write_calibration_csv,
    )

    frames = _lift_frames(8)
    correct = sum(right for _, right, _ in frames)
    m = _run(tmp_path, "r0", _bins([0.7], [len(frames)], [correct]), frames=frames)
    (c,) = calibration_summary([m])
    assert c["ece"] == pytest.approx(0.7 - 8 / 14, abs=1e-6)
    assert not c["calibrated"].holds(c["ece"]) and c["lift_wise"].holds(c["ece"])
    assert c["verdict"] == "lift-wise only"
    assert c["runs_calibrated"] == 0 and c["runs_calibrated_lift_wise"] == 1
    md = "\n".join(calibration_md([c]))
    assert "lift-wise only" in md and "never above the mean per-run ECE" in md
    write_calibration_csv(tmp_path / "calibration.csv", [c])
    with open(tmp_path / "calibration.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["verdict"] == "lift-wise only" and row["runs_calibrated_lift_wise"] == "1"
    assert float(row["ece_p95"]) == pytest.approx(c["calibrated"].high, abs=1e-4)
    assert float(row["lift_wise_p95"]) == pytest.approx(c["lift_wise"].high, abs=1e-4)


def test_the_lift_bootstrap_draws_physical_recordings_with_all_their_runs_frames(tmp_path):
    """Five seeds validated on the same 12 recordings, each recording right or wrong in every
    run alike (the recording effect dominates): the interval is the cluster bootstrap over the
    12 recordings, computed here directly, and far wider than resampling the 60 (run,
    recording) pairs as if they were independent."""
    from fillsense.reporting.calibration import calibration_summary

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
    from fillsense.reporting.calibration import calibration_summary
    from fillsense.reporting.groups import summarise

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


def test_a_runs_metrics_hold_the_expected_ece_and_band_of_its_bins(tmp_path):
    """metrics.json beside each ECE (the strategy's and each fused sense's): a calibrated
    predictor's expected ECE and 5th-95th percentile band on the same bins."""
    import json
    from types import SimpleNamespace

    import torch

    from fillsense.strategies.metrics import FillMetrics
    from fillsense.utils.reliability import calibrated_ece

    g = torch.Generator().manual_seed(0)
    probs = (1.5 * torch.randn(300, 3, generator=g)).softmax(-1)
    label = torch.multinomial(probs, 1, generator=g).squeeze(1)
    cb = FillMetrics(["a", "b", "c"], can_abstain=False, scores_are_probabilities=True)
    cb.records = [
        {
            "pred": probs.argmax(-1),
            "probs": probs,
            "label": label,
            "index": torch.arange(300),
            "modality_probs": {"tactile": probs},
        }
    ]
    module = SimpleNamespace(log=lambda *a, **k: None, trainer=SimpleNamespace(world_size=1))
    cb.on_validation_epoch_end(SimpleNamespace(logger=None), module)
    rows = [{"recording": f"r{i // 30}", "stamp_ns": i, "label": "a"} for i in range(300)]
    cb.write(tmp_path, {"strategy": "soft_vote"}, rows)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    bins = metrics["reliability"]
    band = calibrated_ece(bins["count"], bins["confidence_sum"])
    assert metrics["ece_expected"] == pytest.approx(band.expected)
    assert metrics["ece_band"] == pytest.approx([band.low, band.high])
    assert 0.02 < band.low < band.expected < band.high < 0.12
    sense = metrics["modality_calibration"]["tactile"]
    assert sense["ece_band"] == metrics["ece_band"] and "ece_floor" not in metrics

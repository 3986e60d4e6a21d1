"""The report's calibration: each run's ECE judged against a calibrated predictor's on its own
bins and samples, each group's mean per-run ECE against the band of such a mean, the pooled
ECE beside; the report's calibration section, calibration.csv and calibration_runs.csv."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from fillsense.formats.run_files import COL_CONFIDENCE, COL_LABEL, COL_PRED, COL_RECORDING
from fillsense.reporting.runs import predictions
from fillsense.rundir.scan import group_runs
from fillsense.utils.atomic import atomic_path
from fillsense.utils.reliability import (
    RELIABILITY_KEYS,
    CalibratedEce,
    calibrated_ece_draws,
    expected_ece,
    lift_bootstrap,
    lift_wise_ece_draws,
    mean_of_runs,
    pooled_ece,
)

SAMPLE_KEYS = ("confidence", "correct", "lift")  # of lift_confidences, in lift_bootstrap's order


def lift_confidences(rows: list[dict[str, str]] | None) -> dict[str, np.ndarray] | None:
    """Each validation sample's confidence (the strategy's probability of its prediction),
    correctness and lift, from predictions.csv's rows; None where the run wrote no
    confidences (a hard vote, or a run older than the column)."""
    if not rows or not rows[0].get(COL_CONFIDENCE):
        return None
    return {
        "confidence": np.array([float(r[COL_CONFIDENCE]) for r in rows]),
        "correct": np.array([r[COL_PRED] == r[COL_LABEL] for r in rows], float),
        "lift": np.array([r[COL_RECORDING] for r in rows]),
    }


def _draw_seed(run_dir: str) -> int:
    """A run's own seed for its calibrated predictor's draws: the same however the runs are
    grouped (a run's verdict does not change with its group), another for every run (their
    draws independent, as the band of a mean over runs needs)."""
    return int.from_bytes(hashlib.sha256(run_dir.encode()).digest()[:8], "little")


def run_calibration(m: dict) -> dict[str, Any]:
    """One run's ECE and what a perfectly calibrated predictor's ECE is on the same bins and
    samples (``calibrated``: independent samples; ``lift_wise``: a lift's frames right or
    wrong together, where predictions.csv holds each sample's confidence, else None), with
    the draws each band is made of. The ECE is that of the run's reliability bins, the bins
    its band is drawn for (metrics.json's ``ece``, torchmetrics', differs from it only where a
    confidence lies exactly on a bin edge)."""
    bins = {k: np.asarray(m["reliability"][k], float) for k in RELIABILITY_KEYS}
    seed = _draw_seed(m.get("own_dir", m["run_dir"]))
    draws = calibrated_ece_draws(bins["count"], bins["confidence_sum"], seed=seed)
    out: dict[str, Any] = {
        "run_dir": m["run_dir"],
        "seed": m["seed"],
        "n_samples": int(bins["count"].sum()),
        "bins": bins,
        "ece": pooled_ece(*(bins[k] for k in RELIABILITY_KEYS)),
        "calibrated": CalibratedEce.of_draws(
            draws, expected_ece(bins["count"], bins["confidence_sum"])
        ),
        "draws": draws,
        "samples": lift_confidences(predictions(m)),
        "lift_wise": None,
        "lift_draws": None,
    }
    if out["samples"] is not None:
        s = out["samples"]
        out["lift_draws"] = lift_wise_ece_draws(s["confidence"], s["lift"], seed=seed)
        out["lift_wise"] = CalibratedEce.of_draws(out["lift_draws"])
    return out


def _verdict(ece: float, calibrated: CalibratedEce, lift_wise: CalibratedEce | None) -> str:
    """``calibrated``: inside the band of independent samples (and so of any); ``lift-wise
    only``: over it but inside the lift-wise band, calibrated only if the errors come a whole
    lift at a time; ``miscalibrated``: over every band there is."""
    if calibrated.holds(ece):
        return "calibrated"
    return "lift-wise only" if lift_wise is not None and lift_wise.holds(ece) else "miscalibrated"


def _group_calibration(ms: list[dict]) -> dict[str, Any]:
    """A group's runs judged one by one and on their mean per-run ECE (weighted by samples:
    the plain mean where the runs have as many), the mean's band that of the same mean over
    independent calibrated runs; the ECE of their pooled bins beside it, never above the mean
    per-run ECE (errors of opposite sign in different runs cancel in pooled bins), with a
    lift bootstrap of it over the physical recordings."""
    per_run = [run_calibration(m) for m in ms]
    samples = [r["n_samples"] for r in per_run]
    weights = np.asarray(samples, float) / sum(samples)
    ece = float(np.dot(weights, [r["ece"] for r in per_run]))
    calibrated = CalibratedEce.of_draws(
        mean_of_runs([r["draws"] for r in per_run], samples),
        float(np.dot(weights, [r["calibrated"].expected for r in per_run])),
    )
    with_lifts = all(r["lift_wise"] is not None for r in per_run)
    lift_wise = (
        CalibratedEce.of_draws(mean_of_runs([r["lift_draws"] for r in per_run], samples))
        if with_lifts
        else None
    )
    bins = {k: np.sum([r["bins"][k] for r in per_run], axis=0) for k in RELIABILITY_KEYS}
    interval = None
    if with_lifts:
        # the seeds validate on the same physical recordings: one unit of the bootstrap,
        # drawn with its frames of every run (a pair per run would count a recording seen
        # by k seeds as k independent ones)
        interval = lift_bootstrap(
            *(np.concatenate([r["samples"][k] for r in per_run]) for k in SAMPLE_KEYS)
        )
    return {
        "n_runs": len(per_run),
        "n_samples": int(sum(samples)),
        "ece": ece,
        "calibrated": calibrated,
        "lift_wise": lift_wise,
        "runs_calibrated": sum(r["calibrated"].holds(r["ece"]) for r in per_run),
        "runs_calibrated_lift_wise": (
            sum(r["lift_wise"].holds(r["ece"]) for r in per_run) if with_lifts else None
        ),
        "verdict": _verdict(ece, calibrated, lift_wise),
        "runs": per_run,
        "bins": bins,
        "pooled_ece": pooled_ece(*(bins[k] for k in RELIABILITY_KEYS)),
        "lift_interval": interval,
    }


def calibration_summary(runs: list[dict]) -> list[dict]:
    """Per strategy x senses x variant x split (the accuracy table's groups; the unimodal
    recipe is a variant), over the runs that report calibration (a hard vote's vote shares
    are no probabilities): each run's ECE judged against a calibrated predictor's on its bins
    and samples, the mean per-run ECE against the band of such a mean, and the pooled ECE
    beside (``_group_calibration``); mean NLL, each fused sense's mean ECE, and the bins
    summed over runs (the reliability diagram)."""

    def calibrated(m: dict) -> bool:
        bins = m.get("reliability")
        return m.get("ece") is not None and bool(bins) and sum(bins["count"]) > 0

    out = []
    # the variants and senses of all runs, hard votes too: the accuracy table's groups
    for group in group_runs(runs, select=calibrated, once_per_seed=False).groups:
        key, ms = group.key, group.runs
        senses = sorted({s for m in ms for s in m.get("modality_calibration") or {}})
        out.append(
            {
                "strategy": key[0],
                "modalities": key[1],
                "variant": key[2],
                "split": key[3],
                **_group_calibration(ms),
                "nll": float(np.mean([m["nll"] for m in ms])),
                "sense_ece": {
                    s: float(np.mean([m["modality_calibration"][s]["ece"] for m in ms]))
                    for s in senses
                },
            }
        )
    return out


def calibration_tag(c: dict) -> str:
    parts = [c["modalities"], c["variant"], c["split"]]
    return c["strategy"] + "".join(f" ({p})" for p in parts if p)


def _band(b: CalibratedEce | None) -> str:
    return "-" if b is None else f"{b.expected:.3f} ({b.low:.3f}-{b.high:.3f})"


def calibration_md(summary: list[dict]) -> list[str]:
    """The report's calibration section: each group's mean per-run ECE judged against the
    band of a calibrated predictor, the runs judged one by one, the pooled ECE beside; NLL
    and the fused senses' ECE."""
    if not summary:
        return []
    md = [
        "",
        "## Calibration (validation)",
        "",
        "Expected calibration error (15 confidence bins, L1) and negative log-likelihood of the "
        "strategy's class probabilities; for fusions also each fused sense's ECE. With "
        "`unimodal=selected` each unimodal net is temperature-scaled on inner validation "
        "rows carved from the training split (its selection's folds). Hard votes output vote "
        "shares, not probabilities: not listed. An ECE is never 0 on finite samples, and a "
        "perfectly calibrated predictor's ECE spreads around its *expectation* (about half of "
        "its draws below it): beside each ECE, its expectation and its 5-95 % *band* for a "
        "calibrated predictor with the same bins and samples (about 0.07 (0.04-0.09) on 300 "
        "samples, 0.04 (0.02-0.05) on 1000). A run is *calibrated* when its ECE is inside the "
        "band (at or below its 95th percentile). *Independent*: each sample right or wrong on "
        "its own; *lift-wise*: a lift's frames right or wrong together (a net's errors often "
        "come a whole lift at a time, with lifts held out above all), the widest band a "
        "calibrated predictor has. Each group is judged on its *mean per-run ECE* (weighted "
        "by samples) against the band of such a mean over as many independent calibrated "
        "runs, and run by run (*runs calibrated*). *Verdict*: calibrated (inside the "
        "independent band), lift-wise only (inside the lift-wise band only: calibrated only "
        "if the errors come a lift at a time), miscalibrated (over both). The *pooled ECE* "
        "(the runs' bins summed) is beside, not judged: it is never above the mean per-run "
        "ECE, as errors of opposite sign in different runs cancel in pooled bins; its *lift "
        "bootstrap* is the 95 % interval over physical recordings drawn again, each with its "
        "frames of every run. Each run's figures: `calibration_runs.csv`.",
        "",
        "| strategy | runs | samples | ECE, mean per run | calibrated: expected (5-95 %) "
        "| lift-wise: expected (5-95 %) | runs calibrated | verdict "
        "| pooled ECE | lift bootstrap 95 % | NLL | senses' ECE |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in summary:
        senses = ", ".join(f"{s} {v:.3f}" for s, v in c["sense_ece"].items()) or "-"
        interval = (
            "-" if c["lift_interval"] is None else "{:.3f}-{:.3f}".format(*c["lift_interval"])
        )
        inside = f"{c['runs_calibrated']}/{c['n_runs']}"
        if c["runs_calibrated_lift_wise"] is not None:
            inside += f" (lift-wise {c['runs_calibrated_lift_wise']}/{c['n_runs']})"
        md.append(
            f"| {calibration_tag(c)} | {c['n_runs']} | {c['n_samples']} | {c['ece']:.3f} | "
            f"{_band(c['calibrated'])} | {_band(c['lift_wise'])} | {inside} | {c['verdict']} | "
            f"{c['pooled_ece']:.3f} | {interval} | {c['nll']:.3f} | {senses} |"
        )
    return md


def _band_cells(b: CalibratedEce | None) -> list[str]:
    return ["", "", ""] if b is None else [f"{v:.4f}" for v in (b.expected, b.low, b.high)]


def write_calibration_csv(path: Path, summary: list[dict]) -> None:
    """calibration.csv: a row per group (``calibration_summary``)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["strategy", "modalities", "variant", "split", "n_runs", "n_samples"]
            + ["ece_mean_per_run", "ece_expected", "ece_p05", "ece_p95", "runs_calibrated"]
            + ["lift_wise_expected", "lift_wise_p05", "lift_wise_p95"]
            + ["runs_calibrated_lift_wise", "verdict", "pooled_ece"]
            + ["pooled_ece_low", "pooled_ece_high", "nll", "senses_ece"]
        )
        for c in summary:
            lifts = c["runs_calibrated_lift_wise"]
            w.writerow(
                [c["strategy"], c["modalities"], c["variant"], c["split"], c["n_runs"]]
                + [c["n_samples"], f"{c['ece']:.4f}", *_band_cells(c["calibrated"])]
                + [c["runs_calibrated"], *_band_cells(c["lift_wise"])]
                + ["" if lifts is None else lifts, c["verdict"], f"{c['pooled_ece']:.4f}"]
                + [f"{v:.4f}" for v in c["lift_interval"] or ()]
                + ([] if c["lift_interval"] else ["", ""])
                + [f"{c['nll']:.4f}"]
                + [" ".join(f"{s}={v:.4f}" for s, v in c["sense_ece"].items())]
            )


def write_calibration_runs_csv(path: Path, summary: list[dict]) -> None:
    """calibration_runs.csv: a row per run, judged against a calibrated predictor on its
    own bins and samples (``run_calibration``)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["run_dir", "strategy", "modalities", "variant", "split", "seed", "n_samples"]
            + ["ece", "ece_expected", "ece_p05", "ece_p95", "calibrated"]
            + ["lift_wise_expected", "lift_wise_p05", "lift_wise_p95", "calibrated_lift_wise"]
        )
        for c in summary:
            for r in c["runs"]:
                lifts = r["lift_wise"]
                w.writerow(
                    [r["run_dir"], c["strategy"], c["modalities"], c["variant"], c["split"]]
                    + [r["seed"], r["n_samples"], f"{r['ece']:.4f}"]
                    + [*_band_cells(r["calibrated"]), r["calibrated"].holds(r["ece"])]
                    + [*_band_cells(lifts), "" if lifts is None else lifts.holds(r["ece"])]
                )

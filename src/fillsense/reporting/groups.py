"""The report's groups: one row per strategy x senses x variant x split
(``scan.group_runs``), seeds pooled, with everything the tables and figures show of it."""

from __future__ import annotations

from typing import Any

import numpy as np

from fillsense.reporting.lifts import anytime_accuracy, anytime_summary, is_sequential, lift_rule
from fillsense.reporting.paper import paper_figure
from fillsense.reporting.protocols import in_report_order, protocol
from fillsense.reporting.runs import predictions
from fillsense.rundir.scan import group_runs, lifts_held_out, mean_std, run_config, run_fold


def _undecided_by_class(runs: list[dict]) -> np.ndarray | None:
    """Each true class's undecided samples summed over runs (metrics.json's
    ``undecided_by_class``); None where a run predates the key."""
    per_run = [m.get("undecided_by_class") for m in runs]
    return None if any(u is None for u in per_run) else np.sum(per_run, axis=0)


def summarise(runs: list[dict]) -> tuple[list[dict], dict[str, Any]]:
    """One row per strategy x senses x variant x split (``scan.group_runs``); seeds pooled,
    each seed once (the same config and seed twice: counted once, said so)."""
    grouping = group_runs(runs)
    rows = []
    for group in grouping.groups:
        key, kept = group.key, group.runs
        names = kept[0]["class_names"]
        per, absent = {}, {}
        for c in names:
            vals = [m["per_class_accuracy"].get(c) for m in kept]
            present = [v for v in vals if v is not None]
            per[c] = float(np.mean(present)) * 100 if present else None
            if len(present) < len(vals):
                absent[c] = len(vals) - len(present)
        whole = all(lifts_held_out(m) for m in kept)
        per_run = (
            [anytime_accuracy(predictions(m), sequential=is_sequential(m)) for m in kept]
            if whole
            else []
        )
        # the per-lift figure is the anytime figures' whole lift by majority, a sequential
        # kind's by its own verdict
        lifts = [a[lift_rule(a)][None] for a in per_run if a is not None]
        anytime = anytime_summary(per_run) if whole else None
        und = [m["undecided_rate"] for m in kept if m.get("undecided_rate") is not None]
        mean, std = mean_std([m["accuracy"] for m in kept])
        rows.append(
            {
                "strategy": key[0],
                "modalities": key[1],
                "variant": key[2],
                "split": key[3],  # its name (table.csv's column)
                "run_split": group.run_split,  # its fields, what the tables ask
                "protocol": protocol(group.run_split),
                "n_runs": len(kept),
                "mean": mean,
                "std": std,
                "seeds": sorted(m["seed"] for m in kept),
                "lift": mean_std(lifts) if lifts else None,
                "anytime": anytime,
                "lifts_held_out": whole,
                # k-fold cross-validation: each fold's runs (over seeds), pooled above
                "per_fold": {
                    f: mean_std([m["accuracy"] for m in kept if run_fold(m) == f])
                    for f in sorted({run_fold(m) for m in kept} - {None})
                },
                "paper": paper_figure(key[0], kept[0]["modalities"], run_config(kept[0]), names),
                "per_class": per,
                "absent": absent,
                "class_names": names,
                "confusion": np.sum([np.array(m["confusion_matrix"]) for m in kept], axis=0),
                "undecided_by_class": _undecided_by_class(kept),
                "undecided": float(np.mean(und)) * 100 if und else None,
            }
        )
    return rows, {
        "vary_modalities": grouping.vary_modalities,
        "keys": grouping.keys,
        "splits": in_report_order(r["run_split"] for r in rows),
        "duplicates": grouping.duplicates,
    }

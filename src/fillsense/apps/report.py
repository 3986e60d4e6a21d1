"""``python -m fillsense.report SWEEP_DIR``: the paper's tables and figures from a sweep.

Reads run directories only (metrics.json, predictions.csv, failure markers; found and
grouped by ``fillsense.rundir.scan``), never torch, so it works on a sweep copied off a
cluster. Writes report.md, table.csv, per_class.csv, per_class.png, one
confusion_<group>.png per group, calibration.csv, calibration_runs.csv and one
reliability_<group>.png per calibrated group into SWEEP_DIR and prints the main table."""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import re
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fillsense.rundir import files
from fillsense.rundir.files import RunDirError
from fillsense.rundir.scan import (
    SPLIT_KEY,
    collect,
    config_matches,
    group_runs,
    lifts_held_out,
    mean_std,
    missing_runs,
    rank,
    run_config,
    run_fold,
)
from fillsense.utils.atomic import atomic_path, write_text
from fillsense.utils.plots import confusion_figure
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
from fillsense.verdicts import LIFT_RULES, UNDECIDED, UNDECIDED_NAME, LiftTally

# Table 1 of the paper: validation accuracy over ten runs (mean, std) in %, by strategy, each
# with the config it was measured under (``when``: dotted keys of a run's config, old runs'
# names read too, scan.RENAMED_KEYS): a group is set beside the paper's figure only where its
# config matches. Mid fusion is the paper's with in-sample stacking (cross_fit is not what
# the paper measured).
PAPER: dict[str, dict[str, Any]] = {
    "tactile": {"figure": (74.9, 2.2)},
    "proprio": {"figure": (43.3, 1.4)},
    "vision": {"figure": (60.9, 8.2)},
    "hard_vote": {"figure": (65.4, 5.8)},
    "soft_vote": {"figure": (83.5, 4.9)},
    "mid_fusion": {"figure": (90.6, 3.7), "when": {"stacking.method": "in_sample"}},
    "sensor_fusion": {"figure": (82.8, 6.8)},
}
# The paper's senses: its fusions fuse all three (conf/data/simulated.yaml keeps the names).
PAPER_SENSES = ("vision", "tactile", "proprio")
# The paper's seven classes (conf/data/simulated.yaml): Table 1 is beside runs of these only.
PAPER_CLASSES = (
    "bottle_empty",
    "bottle_half",
    "bottle_full",
    "spam_empty",
    "spam_full",
    "can_empty",
    "can_full",
)


class ReportError(RunDirError):
    pass


PROTOCOLS = {
    "sample": "paper protocol (split=sample)",
    "recording": "lifts held out (split=recording)",
}


def _protocol(split: str) -> str:
    """A split's name in the tables: what it holds out, and its folds (``scan.split_name``)."""
    base, _, folds = split.partition(", ")
    if base in PROTOCOLS:
        label = PROTOCOLS[base]
    elif base.startswith("group="):
        column = base.removeprefix("group=")
        label = f"whole {column}s held out (split=group, group={column})"
    else:
        label = f"split={base}"
    return label + (f", {folds}" if folds else "")


def _unseen(split: str) -> bool:
    """A split that holds out groups coarser than lifts (containers, instances, sessions)."""
    return split.startswith("group=") and not split.startswith("group=recording")


def _paper(
    strategy: str, modalities: list[str], flat: dict, class_names: list[str]
) -> tuple[float, float] | None:
    """The paper's number, where the run is the paper's task (its seven classes) and method:
    fusions of all three senses, under the config of the paper's figure (``PAPER``)."""
    if set(class_names) != set(PAPER_CLASSES) or len(class_names) != len(PAPER_CLASSES):
        return None
    fusion = len(modalities) > 1
    if fusion and sorted(modalities) != sorted(PAPER_SENSES):
        return None
    paper = PAPER.get(strategy)
    if paper is None or not config_matches(flat, paper.get("when", {})):
        return None
    return paper["figure"]


def predictions(run: dict) -> list[dict[str, str]] | None:
    """A run's predictions.csv rows (None without the file), read once per run: the lift
    accuracy and the lift-wise calibration both read them."""
    if "predictions" not in run:
        path = Path(run.get("path", run["run_dir"])) / files.PREDICTIONS
        if path.exists():
            with open(path, newline="") as f:
                run["predictions"] = list(csv.DictReader(f))
        else:
            run["predictions"] = None
    return run["predictions"]


def _lift_rows(rows: list[dict[str, str]]) -> dict[str, list[dict[str, str]]]:
    """predictions.csv's rows by lift (recording), each lift's in time order."""
    lifts: dict[str, list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        lifts[row["recording"]].append(row)
    return {rec: sorted(lift, key=lambda r: int(r["stamp_ns"])) for rec, lift in lifts.items()}


def _classes(rows: list[dict[str, str]]) -> tuple[list[str], bool]:
    """The classes of predictions.csv's rows (its ``prob_<class>`` columns' order, else the
    names it holds) and whether the rows hold the strategy's probabilities."""
    classes = [k.removeprefix("prob_") for k in rows[0] if k.startswith("prob_")]
    if classes and rows[0][f"prob_{classes[0]}"] != "":
        return classes, True
    names = {r["label"] for r in rows} | {r["pred"] for r in rows}
    return sorted(names - {UNDECIDED_NAME}), False


def _lift_tally(classes: list[str], with_probs: bool, sequential: bool) -> tuple[LiftTally, Any]:
    """A fresh tally of a lift and how to add predictions.csv's rows to it."""
    index = {c: i for i, c in enumerate(classes)}
    tally = LiftTally(len(classes), with_probs=with_probs, sequential=sequential)

    def add(lift_rows: list[dict[str, str]]) -> None:
        preds = [UNDECIDED if r["pred"] == UNDECIDED_NAME else index[r["pred"]] for r in lift_rows]
        probs = (
            [[float(r[f"prob_{c}"]) for c in classes] for r in lift_rows] if with_probs else None
        )
        tally.add(preds, probs)

    return tally, add


def _right(verdict: int | None, classes: list[str], label: str) -> bool:
    return verdict is not None and classes[verdict] == label


def lift_accuracy(rows: list[dict[str, str]] | None) -> float | None:
    """The share of held-out lifts whose majority verdict (``fillsense.verdicts``: undecided
    samples are no votes, a tie goes to the summed log-probabilities where the rows hold
    them, else it is undecided, and wrong) is the lift's class, from predictions.csv's rows."""
    if not rows:
        return None
    classes, with_probs = _classes(rows)
    right = 0
    for lift in _lift_rows(rows).values():
        tally, add = _lift_tally(classes, with_probs, sequential=False)
        add(lift)
        right += _right(tally.verdicts().majority, classes, lift[0]["label"])
    return right / len({r["recording"] for r in rows})


# The anytime horizons: seconds from a held-out lift's first sample (None: the whole lift).
ANYTIME_S: tuple[float | None, ...] = (0.5, 1.0, 2.0, 4.0, None)


def anytime_accuracy(
    rows: list[dict[str, str]] | None,
    horizons: tuple[float | None, ...] = ANYTIME_S,
    sequential: bool = False,
) -> dict[str, dict[float | None, float]] | None:
    """Per-lift accuracy from only each held-out lift's samples stamped within the first t
    seconds of its first one, for each t of ``horizons``, by each rule of ``LIFT_RULES``
    (``fillsense.verdicts``; ``log_prob`` only where predictions.csv holds the strategy's
    ``prob_<class>`` columns, ``own`` only for a ``sequential`` run's); None without
    predictions."""
    if not rows:
        return None
    classes, with_probs = _classes(rows)
    lifts = _lift_rows(rows)
    has = {"majority": True, "log_prob": with_probs, "own": sequential}
    out = {rule: dict.fromkeys(horizons, 0.0) for rule in LIFT_RULES if has[rule]}
    # each lift's rows added once, in time order, to one tally read at every horizon
    ordered = sorted(horizons, key=lambda t: np.inf if t is None else t)
    for lift in lifts.values():
        since = np.array([int(r["stamp_ns"]) for r in lift])
        since -= since[0]
        tally, add = _lift_tally(classes, with_probs, sequential)
        added = 0
        for t in ordered:
            upto = len(lift) if t is None else int(np.searchsorted(since, t * 1e9, "right"))
            add(lift[added:upto])
            added = upto
            verdicts = tally.verdicts()
            for rule in out:
                out[rule][t] += _right(verdicts.by(rule), classes, lift[0]["label"])
    return {rule: {t: n / len(lifts) for t, n in by_t.items()} for rule, by_t in out.items()}


def _sequential(run: dict) -> bool:
    """Whether a run's scores of a sample read its lift so far (metrics.json's
    ``sequential``; a run older than the key was of a frame strategy)."""
    return bool(run.get("sequential", False))


def lift_rule(anytime: dict) -> str:
    """The rule of a run's per-lift figure: its own verdict where it has one, else the
    majority of frames."""
    return "own" if "own" in anytime else "majority"


def _anytime_summary(per_run: list[dict | None]) -> dict[str, dict] | None:
    """Mean ± std over runs of each rule's anytime accuracy (%), for the rules every run has."""
    runs = [a for a in per_run if a is not None]
    if not runs:
        return None
    rules = [r for r in LIFT_RULES if all(r in a for a in runs)]
    return {rule: {t: mean_std([a[rule][t] for a in runs]) for t in ANYTIME_S} for rule in rules}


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
            [anytime_accuracy(predictions(m), sequential=_sequential(m)) for m in kept]
            if whole
            else []
        )
        # the per-lift figure is the anytime figures' whole lift by majority, a sequential
        # kind's by its own verdict
        lifts = [a[lift_rule(a)][None] for a in per_run if a is not None]
        anytime = _anytime_summary(per_run) if whole else None
        und = [m["undecided_rate"] for m in kept if m.get("undecided_rate") is not None]
        mean, std = mean_std([m["accuracy"] for m in kept])
        rows.append(
            {
                "strategy": key[0],
                "modalities": key[1],
                "variant": key[2],
                "split": key[3],
                "protocol": _protocol(key[3]),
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
                "paper": _paper(key[0], kept[0]["modalities"], run_config(kept[0]), names),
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
        "splits": sorted({r["split"] for r in rows}, key=lambda s: (rank(s, PROTOCOLS), s)),
        "duplicates": grouping.duplicates,
    }


def _pm(mean_std: tuple[float, float] | None, n: int | None = None) -> str:
    if mean_std is None:
        return "-"
    return f"{mean_std[0]:.1f} ± {mean_std[1]:.1f}" + (f" ({n})" if n is not None else "")


def headline(rows: list[dict], grouping: dict) -> tuple[list[str], list[list[str]]]:
    """The main table: strategy (x senses x variant) by protocol, side by side, with the
    leakage gap (sample minus recording), per-lift accuracy and the paper's Table 1."""
    splits = grouping["splits"]
    lines: dict[tuple, dict[str, dict]] = defaultdict(dict)
    for r in rows:
        lines[(r["strategy"], r["modalities"], r["variant"])][r["split"]] = r
    any_variant = any(k[2] for k in lines)
    both = "sample" in splits and "recording" in splits
    # containers never seen: the gap from lifts held out to whole groups held out
    unseen = [s for s in splits if _unseen(s)] if "recording" in splits else []
    lifted = [s for s in splits if any(r["lifts_held_out"] for r in rows if r["split"] == s)]
    header = ["strategy"] + (["senses"] if grouping["vary_modalities"] else [])
    header += ["variant"] if any_variant else []
    header += [f"{_protocol(s)} %" for s in splits]
    header += ["leakage gap (sample - recording)"] if both else []
    header += [f"unseen gap (recording - {s})" for s in unseen]
    header += [f"per lift % (split={s})" for s in lifted]
    # the paper's column only where some row is the paper's task and method
    with_paper = any(r["paper"] for r in rows)
    header += ["paper Table 1 % (split=sample)"] if with_paper else []
    body = []
    for (strategy, mods, var), by_split in lines.items():
        cells = [strategy] + ([mods] if grouping["vary_modalities"] else [])
        cells += [var or "-"] if any_variant else []
        cells += [
            _pm((by_split[s]["mean"], by_split[s]["std"]), by_split[s]["n_runs"])
            if s in by_split
            else "-"
            for s in splits
        ]
        if both:
            gap = (
                by_split["sample"]["mean"] - by_split["recording"]["mean"]
                if "sample" in by_split and "recording" in by_split
                else None
            )
            cells.append("-" if gap is None else f"{gap:+.1f}")
        for s in unseen:
            gap = (
                by_split["recording"]["mean"] - by_split[s]["mean"]
                if "recording" in by_split and s in by_split
                else None
            )
            cells.append("-" if gap is None else f"{gap:+.1f}")
        for s in lifted:
            cells.append(_pm(by_split[s]["lift"]) if s in by_split else "-")
        paper = next((r["paper"] for r in by_split.values() if r["paper"]), None)
        cells += [_pm(paper)] if with_paper else []
        body.append(cells)
    return header, body


def _fold_table(rows: list[dict], several: bool) -> list[str]:
    """Under k-fold cross-validation, each fold's accuracy (mean ± std over its seeds): the
    folds hold out other groups, so their spread is the split's own."""
    folded = [r for r in rows if r["per_fold"]]
    if not folded:
        return []
    k = max(len(r["per_fold"]) for r in folded)
    header = ["strategy", *[f"fold {f}" for f in range(k)]]
    body = [[_tag(r, several), *[_pm(r["per_fold"].get(f)) for f in range(k)]] for r in folded]
    return [
        "## Per fold (k-fold cross-validation, mean ± std over seeds)",
        "",
        "Each fold holds out other groups; the rows above pool folds and seeds.",
        "",
        *_md_table(header, body),
        "",
    ]


def _horizon(t: float | None) -> str:
    return "whole lift" if t is None else f"{t:g} s"


def _reaches(curve: dict, share: float = 0.9) -> str:
    """The first horizon whose mean accuracy is at least ``share`` of the whole lift's."""
    goal = share * curve[None][0]
    return next(_horizon(t) for t in ANYTIME_S if t is None or curve[t][0] >= goal)


def _anytime_table(rows: list[dict], several: bool) -> list[str]:
    """Per-lift accuracy from the first t seconds of each held-out lift, by both rules."""
    timed = [r for r in rows if r["anytime"]]
    if not timed:
        return []
    header = ["strategy", "verdict from", *[_horizon(t) for t in ANYTIME_S], "90 % of whole by"]
    names = {
        "majority": "majority of frames",
        "log_prob": "summed log-probabilities",
        "own": "its own (read the lift so far)",
    }
    body = [
        [_tag(r, several), names[rule], *[_pm(curve[t]) for t in ANYTIME_S], _reaches(curve)]
        for r in timed
        for rule, curve in r["anytime"].items()
    ]
    return [
        "## Anytime: one verdict per lift from its first seconds (held-out lifts)",
        "",
        "Per-lift accuracy % (mean ± std over runs) from only the samples within t seconds of "
        "each held-out lift's first sample (the held phase's start): the majority of the "
        "frames' predictions (undecided frames are no votes; a tie goes to the tied class of "
        "the larger summed log-probability, else it is undecided, and wrong: "
        "`fillsense.verdicts`) or the class of their summed log-probabilities "
        "(strategies that give probabilities; a hard vote gives vote shares), and a temporal "
        "strategy's own verdict (its prediction at the last sample seen, having read the lift "
        "up to it). The last column: how soon a verdict reaches 90 % of its whole-lift "
        "accuracy.",
        "",
        *_md_table(header, body),
        "",
    ]


def anytime_figure(rows: list[dict], several: bool):
    """Per-lift accuracy against the seconds of the lift seen, a line per strategy (its own
    verdict where it has one, else summed log-probabilities where it has them, else the
    majority), a panel per split."""
    from matplotlib import pyplot as plt

    timed = [r for r in rows if r["anytime"]]
    splits = sorted({r["split"] for r in timed})
    fig, axes = plt.subplots(1, len(splits), figsize=(5.5 * len(splits), 4), squeeze=False)
    finite = [t for t in ANYTIME_S if t is not None]
    xs = [*finite, 2 * finite[-1]]  # the whole lift drawn one doubling further on
    for ax, split in zip(axes[0], splits, strict=True):
        for r in (r for r in timed if r["split"] == split):
            rule = next(k for k in ("own", "log_prob", "majority") if k in r["anytime"])
            curve = r["anytime"][rule]
            label = _tag(r, False) + {"own": "", "log_prob": "", "majority": " (majority)"}[rule]
            ax.plot(xs, [curve[t][0] for t in ANYTIME_S], marker="o", label=label)
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [*(f"{t:g}" for t in finite), "whole"])
        ax.set_xlabel("seconds of the held phase seen")
        ax.set_ylabel("per-lift accuracy %")
        ax.set_ylim(0, 100)
        ax.set_title(_protocol(split), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _text_table(header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]

    def fmt(row: list[str]) -> str:
        return "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    return "\n".join([fmt(header), rule, *[fmt(r) for r in body]])


def _md_table(header: list[str], body: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *["| " + " | ".join(r) + " |" for r in body],
    ]


def _tag(r: dict, several_splits: bool) -> str:
    """A row's label: strategy (senses) [variant] and, where the sweep has several, split."""
    return (
        r["strategy"]
        + (f" ({r['modalities']})" if r["modalities"] else "")
        + (f" [{r['variant']}]" if r["variant"] else "")
        + (f", split={r['split']}" if several_splits else "")
    )


def _file_tag(r: dict, several_splits: bool) -> str:
    parts = [r["strategy"], r["modalities"], r["variant"], r["split"] if several_splits else ""]
    tag = re.sub(r"[^A-Za-z0-9_.=+-]+", "_", "_".join(p for p in parts if p))
    if len(tag) > 120:  # many varying keys (two recipes): a file name has at most 255 bytes
        tag = f"{tag[:100]}_{hashlib.sha256(tag.encode()).hexdigest()[:10]}"
    return tag


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def per_class_grids(rows: list[dict]) -> dict[str, tuple[list[str], np.ndarray]]:
    """Per split (in the report's order): the groups' labels (strategy, senses, variant)
    and their mean accuracy per class in %, groups x classes (NaN where a class has no
    validation sample): what per_class.png draws."""
    names = rows[0]["class_names"]
    splits = sorted({r["split"] for r in rows}, key=lambda s: (rank(s, PROTOCOLS), s))
    grids = {}
    for split in splits:
        mine = [r for r in rows if r["split"] == split]
        values = [
            [np.nan if r["per_class"][c] is None else r["per_class"][c] for c in names]
            for r in mine
        ]
        grids[split] = ([_tag(r, False) for r in mine], np.array(values, float))
    return grids


def per_class_figure(rows: list[dict]):
    """A heatmap of accuracy per class per protocol: a row per group, a column per class,
    each cell written with its value (14 groups in bars would need 14 colours)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = rows[0]["class_names"]
    grids = per_class_grids(rows)
    heights = [len(labels) for labels, _ in grids.values()]
    width = max(len(label) for labels, _ in grids.values() for label in labels)
    fig, axes = plt.subplots(
        len(grids),
        1,
        figsize=(2.5 + 0.07 * width + 0.95 * len(names), 1.6 * len(grids) + 0.42 * sum(heights)),
        gridspec_kw={"height_ratios": heights},
        squeeze=False,
    )
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")
    for ax, (split, (labels, values)) in zip(axes[:, 0], grids.items(), strict=True):
        image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, vmin=0, vmax=100, aspect="auto")
        for (i, j), v in np.ndenumerate(values):
            text = "n/a" if np.isnan(v) else f"{v:.0f}"
            light = np.isnan(v) or v > 60  # viridis is light at the top of its range
            ax.text(
                j,
                i,
                text,
                ha="center",
                va="center",
                fontsize=8,
                color="black" if light else "white",
            )
        ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
        ax.set_yticks(range(len(labels)), labels)
        ax.set_title(f"{_protocol(split)}: accuracy per class %, mean over runs", fontsize=9)
        fig.colorbar(image, ax=ax, fraction=0.03, pad=0.02)
    fig.tight_layout()
    return fig


def _plots(sweep: Path, rows: list[dict], several: bool) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    written = []
    names = rows[0]["class_names"]
    fig = per_class_figure(rows)
    with atomic_path(sweep / "per_class.png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    written.append("per_class.png")
    if any(r["anytime"] for r in rows):
        fig = anytime_figure(rows, several)
        with atomic_path(sweep / "anytime.png") as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)
        written.append("anytime.png")
    for r in rows:
        abstains = r["undecided"] is not None  # a strategy that can leave samples undecided
        rows_over = (
            "rows over decided samples\n(undecided not counted per class: runs older than "
            "undecided_by_class)"
            if abstains and r["undecided_by_class"] is None
            else "rows over all samples"
        )
        fig = confusion_figure(
            r["confusion"],
            names,
            show="fraction",
            title=f"{_tag(r, True)}: summed over {r['n_runs']} runs, {rows_over}",
            undecided=r["undecided_by_class"] if abstains else None,
        )
        name = f"confusion_{_file_tag(r, several)}.png"
        with atomic_path(sweep / name) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        written.append(name)
    return written


SAMPLE_KEYS = ("confidence", "correct", "lift")  # of lift_confidences, in lift_bootstrap's order


def lift_confidences(rows: list[dict[str, str]] | None) -> dict[str, np.ndarray] | None:
    """Each validation sample's confidence (the strategy's probability of its prediction),
    correctness and lift, from predictions.csv's rows; None where the run wrote no
    confidences (a hard vote, or a run older than the column)."""
    if not rows or not rows[0].get("confidence"):
        return None
    return {
        "confidence": np.array([float(r["confidence"]) for r in rows]),
        "correct": np.array([r["pred"] == r["label"] for r in rows], float),
        "lift": np.array([r["recording"] for r in rows]),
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


def _calibration_tag(c: dict) -> str:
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
            f"| {_calibration_tag(c)} | {c['n_runs']} | {c['n_samples']} | {c['ece']:.3f} | "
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


def reliability_figure(c: dict):
    """A reliability diagram: accuracy against confidence per bin (bars), the diagonal, and
    the share of samples per bin."""
    from matplotlib import pyplot as plt

    count, conf, correct = (c["bins"][k] for k in ("count", "confidence_sum", "correct"))
    n = len(count)
    edges = np.linspace(0, 1, n + 1)
    used = count > 0
    acc = np.divide(correct, count, out=np.zeros(n), where=used)
    mean_conf = np.divide(conf, count, out=np.zeros(n), where=used)
    fig, (ax, share) = plt.subplots(
        2, 1, figsize=(4.6, 5.4), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    ax.bar(edges[:-1], acc, width=1 / n, align="edge", edgecolor="k", alpha=0.75, label="accuracy")
    ax.plot(mean_conf[used], acc[used], "o", color="C1", ms=3, label="mean confidence")
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(
        f"{_calibration_tag(c)}, {c['n_runs']} runs: {c['verdict']}\n"
        f"ECE {c['ece']:.3f} mean per run (calibrated <= {c['calibrated'].high:.3f})\n"
        f"these bins pooled: ECE {c['pooled_ece']:.3f}; NLL {c['nll']:.3f}",
        fontsize=7,
    )
    share.bar(edges[:-1], count / max(count.sum(), 1), width=1 / n, align="edge", color="C2")
    share.set_xlabel("confidence")
    share.set_ylabel("share")
    fig.tight_layout()
    return fig


def reliability_plots(sweep: Path, summary: list[dict]) -> list[str]:
    """One reliability_<group>.png per calibration group."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    written = []
    several = len({c["split"] for c in summary}) > 1
    for c in summary:
        name = f"reliability_{_file_tag(c, several)}.png"
        fig = reliability_figure(c)
        with atomic_path(sweep / name) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        written.append(name)
    return written


def _skipped(runs: list[dict]) -> dict[str, tuple[int, str]]:
    """The bad recordings the runs' caches left out: recording -> (runs, error)."""
    out: dict[str, tuple[int, str]] = {}
    for m in runs:
        for rec, error in (m.get("skipped_recordings") or {}).items():
            out[rec] = (out.get(rec, (0, error))[0] + 1, error)
    return dict(sorted(out.items()))


def _pooled(sweep: Path, pooled: Sequence[Path]):
    """The finished, failed and missing runs of ``sweep`` and of each ``pooled`` sweep, their
    run directories relative to ``sweep``."""
    runs, failed, missing = [], [], []
    for d in [sweep, *pooled]:
        if not d.is_dir():
            raise ReportError(f"{d}: no such sweep directory")
        done, bad = collect(d)
        rel = Path(os.path.relpath(d, sweep))
        # the draw seed keeps the run's name in its own sweep: pooling changes no verdict
        runs += [m | {"run_dir": str(rel / m["run_dir"]), "own_dir": m["run_dir"]} for m in done]
        failed += [f | {"run_dir": str(rel / f["run_dir"])} for f in bad]
        missing += [str(rel / m) for m in missing_runs(d)]
    return runs, failed, missing


def report(sweep: Path, plots: bool = True, pooled: Sequence[Path] = ()) -> str:
    """Write ``sweep``'s report (report.md, the CSVs, the figures) into ``sweep`` and return
    its text summary. ``pooled``: other sweeps whose runs join the tables (make demo's two
    protocols beside ``experiment=unseen``'s containers held out)."""
    runs, failed, missing = _pooled(Path(sweep), [Path(p) for p in pooled])
    if not runs:
        raise ReportError(
            f"{sweep}: no finished run (no metrics.json below it)"
            + (f"; {len(failed)} failed runs" if failed else "")
            + (f"; {len(missing)} runs without a result or failure marker" if missing else "")
        )
    rows, grouping = summarise(runs)
    names = rows[0]["class_names"]
    several = len(grouping["splits"]) > 1
    header, body = headline(rows, grouping)
    table = _text_table(header, body)
    with atomic_path(sweep / "table.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "strategy",
                "modalities",
                "variant",
                "split",
                "mean_accuracy",
                "std_accuracy",
                "n_runs",
                "seeds",
                "per_lift_mean",
                "per_lift_std",
                "paper_mean",
                "paper_std",
                "undecided_rate",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r["strategy"],
                    r["modalities"],
                    r["variant"],
                    r["split"],
                    f"{r['mean']:.2f}",
                    f"{r['std']:.2f}",
                    r["n_runs"],
                    " ".join(map(str, r["seeds"])),
                    *((f"{r['lift'][0]:.2f}", f"{r['lift'][1]:.2f}") if r["lift"] else ("", "")),
                    *(r["paper"] or ("", "")),
                    "" if r["undecided"] is None else f"{r['undecided']:.2f}",
                ]
            )
    with atomic_path(sweep / "per_class.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["strategy", "modalities", "variant", "split", *names])
        for r in rows:
            w.writerow(
                [r["strategy"], r["modalities"], r["variant"], r["split"]]
                + ["" if r["per_class"][c] is None else f"{r['per_class'][c]:.2f}" for c in names]
            )
    images = _plots(sweep, rows, several) if plots else []
    calibrated = calibration_summary(runs)
    write_calibration_csv(sweep / "calibration.csv", calibrated)
    write_calibration_runs_csv(sweep / "calibration_runs.csv", calibrated)
    images += reliability_plots(sweep, calibrated) if plots else []
    keys = [k for k in grouping["keys"] if k != SPLIT_KEY]
    grouped = (
        "Runs are grouped by strategy"
        + (", senses" if grouping["vary_modalities"] else "")
        + ", split"
        + (
            " and what else differs between their configs: " + ", ".join(f"`{k}`" for k in keys)
            if keys
            else "; nothing else differs between their configs"
        )
        + ". Seeds are pooled (mean ± std over runs; keys that follow the seed one-to-one, "
        "such as `data.seed`, with them); a seed is counted once per group."
    )
    warnings = [
        f"duplicate: `{a}` is the same config and seed as `{b}`: counted once"
        for a, b in grouping["duplicates"]
    ]
    warnings += [
        f"{_tag(r, several)}: no validation sample of {c} in {n} of {r['n_runs']} runs: "
        "left out of that class's mean"
        for r in rows
        for c, n in r["absent"].items()
    ]
    md = [
        f"# Sweep report: {sweep.name}"
        + "".join(f" + {Path(p).name}" for p in pooled)
        + (" (runs pooled)" if pooled else ""),
        "",
        f"{len(runs)} finished runs, {len(failed)} failed, {len(missing)} missing.",
        "",
        grouped,
        "",
        "## Validation accuracy by protocol (mean ± std over runs, runs in brackets)",
        "",
        "`split=sample` is the paper's protocol (a random 80:20 split over samples: frames of "
        "one lift on both sides); `split=recording` holds whole lifts out. The leakage gap is "
        "what a net gains from having seen other frames of the validation lifts. Per lift: "
        "the share of held-out lifts whose samples' majority vote is right (the rule of "
        "the anytime table below, the robot's and predict's too; a temporal "
        "strategy's: its own verdict at each lift's last sample; its per-sample accuracy is "
        "that of its verdicts so far, at every sample of the lift). The paper's "
        "Table 1 was measured under its protocol, with its method (mid fusion: in-sample "
        "stacking).",
        "",
        *_md_table(header, body),
        "",
        *_fold_table(rows, several),
        *_anytime_table(rows, several),
        "## Accuracy per class (%, each row's split)",
        "",
        "| strategy | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for r in rows:
        md.append(
            f"| {_tag(r, True)} | " + " | ".join(_pct(r["per_class"][c]) for c in names) + " |"
        )
    und = [r for r in rows if r["undecided"] is not None]
    if und:
        md += ["", "## Undecided (a hard vote's ties, counted as wrong)", ""]
        md += [f"- {_tag(r, True)}: {r['undecided']:.1f} % of samples" for r in und]
    md += calibration_md(calibrated)
    if warnings:
        md += ["", "## Warnings", ""] + [f"- {w}" for w in warnings]
    skipped = _skipped(runs)
    if skipped:
        md += ["", "## Recordings left out (bad, `data.on_bad_recording=skip`)", ""]
        md += [f"- `{rec}` ({n} runs): {error}" for rec, (n, error) in skipped.items()]
    md += ["", "## Failed runs", ""]
    md += [f"- `{f['run_dir']}`: {f['error']}" for f in failed] or ["none"]
    md += ["", "## Missing runs (no metrics.json, no FAILED.txt: killed, or still running)", ""]
    md += [f"- `{d}`" for d in missing] or ["none"]
    if images:
        md += ["", "## Figures", ""] + [f"![{i}]({i})" for i in images]
    write_text(sweep / "report.md", "\n".join(md) + "\n")
    notes = [f"WARNING {w}" for w in warnings]
    notes += [f"LEFT OUT {rec} ({n} runs): {error}" for rec, (n, error) in skipped.items()]
    notes += [f"FAILED {f['run_dir']}: {f['error']}" for f in failed]
    notes += [f"MISSING {d}: no metrics.json and no FAILED.txt" for d in missing]
    return "\n".join([grouped, "", table, *notes])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.report", description=__doc__)
    ap.add_argument("sweep_dir", type=Path, help="the sweep to report on; the report goes here")
    ap.add_argument(
        "--with",
        dest="pooled",
        type=Path,
        action="append",
        default=[],
        metavar="SWEEP_DIR",
        help="pool this sweep's runs into the tables too (repeatable), e.g. make demo's "
        "beside experiment=unseen's",
    )
    ap.add_argument("--no-plots", action="store_true", help="tables only")
    args = ap.parse_args(argv)
    try:
        print(report(args.sweep_dir, plots=not args.no_plots, pooled=args.pooled))
    except RunDirError as e:
        print(f"fillsense.report: error: {e}", file=sys.stderr)
        return 2
    print(
        f"\nwritten: {args.sweep_dir / 'report.md'}, table.csv, per_class.csv, calibration.csv, "
        "calibration_runs.csv, PNGs"
    )
    return 0

"""The report's accuracy tables: the main table by protocol (text and markdown), per fold,
anytime, per class, and table.csv and per_class.csv, from ``groups.summarise``'s rows."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

from fillsense.reporting.lifts import ANYTIME_S
from fillsense.reporting.protocols import RECORDING, SAMPLE, protocol, unseen
from fillsense.rundir.scan import RunSplit
from fillsense.utils.atomic import atomic_path


def pm(mean_std: tuple[float, float] | None, n: int | None = None) -> str:
    if mean_std is None:
        return "-"
    return f"{mean_std[0]:.1f} ± {mean_std[1]:.1f}" + (f" ({n})" if n is not None else "")


def pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def tag(r: dict, several_splits: bool) -> str:
    """A row's label: strategy (senses) [variant] and, where the sweep has several, split."""
    return (
        r["strategy"]
        + (f" ({r['modalities']})" if r["modalities"] else "")
        + (f" [{r['variant']}]" if r["variant"] else "")
        + (f", split={r['split']}" if several_splits else "")
    )


def text_table(header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]

    def fmt(row: list[str]) -> str:
        return "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    return "\n".join([fmt(header), rule, *[fmt(r) for r in body]])


def md_table(header: list[str], body: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *["| " + " | ".join(r) + " |" for r in body],
    ]


def _gap(by_split: dict, hi: str, lo: str) -> str:
    """A protocol's mean accuracy less another's (the leakage and unseen gaps), "-" where
    either is missing."""
    if hi not in by_split or lo not in by_split:
        return "-"
    return f"{by_split[hi]['mean'] - by_split[lo]['mean']:+.1f}"


def headline(rows: list[dict], grouping: dict) -> tuple[list[str], list[list[str]]]:
    """The main table: strategy (x senses x variant) by protocol, side by side, with the
    leakage gap (sample minus recording), per-lift accuracy and the paper's Table 1."""
    splits = grouping["splits"]
    lines: dict[tuple, dict[RunSplit, dict]] = defaultdict(dict)
    for r in rows:
        lines[(r["strategy"], r["modalities"], r["variant"])][r["run_split"]] = r
    any_variant = any(k[2] for k in lines)
    both = SAMPLE in splits and RECORDING in splits
    # containers never seen: the gap from lifts held out to whole groups held out
    unseen_splits = [s for s in splits if unseen(s)] if RECORDING in splits else []
    lifted = [s for s in splits if any(r["lifts_held_out"] for r in rows if r["run_split"] == s)]
    header = ["strategy"] + (["senses"] if grouping["vary_modalities"] else [])
    header += ["variant"] if any_variant else []
    header += [f"{protocol(s)} %" for s in splits]
    header += ["leakage gap (sample - recording)"] if both else []
    header += [f"unseen gap (recording - {s.name})" for s in unseen_splits]
    header += [f"per lift % (split={s.name})" for s in lifted]
    # the paper's column only where some row is the paper's task and method
    with_paper = any(r["paper"] for r in rows)
    header += ["paper Table 1 % (split=sample)"] if with_paper else []
    body = []
    for (strategy, mods, var), by_split in lines.items():
        cells = [strategy] + ([mods] if grouping["vary_modalities"] else [])
        cells += [var or "-"] if any_variant else []
        cells += [
            pm((by_split[s]["mean"], by_split[s]["std"]), by_split[s]["n_runs"])
            if s in by_split
            else "-"
            for s in splits
        ]
        if both:
            cells.append(_gap(by_split, SAMPLE, RECORDING))
        cells += [_gap(by_split, RECORDING, s) for s in unseen_splits]
        for s in lifted:
            cells.append(pm(by_split[s]["lift"]) if s in by_split else "-")
        paper = next((r["paper"] for r in by_split.values() if r["paper"]), None)
        cells += [pm(paper)] if with_paper else []
        body.append(cells)
    return header, body


def fold_table(rows: list[dict], several: bool) -> list[str]:
    """Under k-fold cross-validation, each fold's accuracy (mean ± std over its seeds): the
    folds hold out other groups, so their spread is the split's own."""
    folded = [r for r in rows if r["per_fold"]]
    if not folded:
        return []
    k = max(len(r["per_fold"]) for r in folded)
    header = ["strategy", *[f"fold {f}" for f in range(k)]]
    body = [[tag(r, several), *[pm(r["per_fold"].get(f)) for f in range(k)]] for r in folded]
    return [
        "## Per fold (k-fold cross-validation, mean ± std over seeds)",
        "",
        "Each fold holds out other groups; the rows above pool folds and seeds.",
        "",
        *md_table(header, body),
        "",
    ]


def _horizon(t: float | None) -> str:
    return "whole lift" if t is None else f"{t:g} s"


def _reaches(curve: dict, share: float = 0.9) -> str:
    """The first horizon whose mean accuracy is at least ``share`` of the whole lift's."""
    goal = share * curve[None][0]
    return next(_horizon(t) for t in ANYTIME_S if t is None or curve[t][0] >= goal)


def anytime_table(rows: list[dict], several: bool) -> list[str]:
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
        [tag(r, several), names[rule], *[pm(curve[t]) for t in ANYTIME_S], _reaches(curve)]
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
        *md_table(header, body),
        "",
    ]


def per_class_md(rows: list[dict], names: list[str]) -> list[str]:
    """Each group's accuracy per class, each row under its own split."""
    return [
        "## Accuracy per class (%, each row's split)",
        "",
        "| strategy | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
        *[
            f"| {tag(r, True)} | " + " | ".join(pct(r["per_class"][c]) for c in names) + " |"
            for r in rows
        ],
    ]


def write_table_csv(path: Path, rows: list[dict]) -> None:
    """table.csv: a row per group, its accuracy, per-lift accuracy and the paper's figure."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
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


def write_per_class_csv(path: Path, rows: list[dict], names: list[str]) -> None:
    """per_class.csv: a row per group, its accuracy per class."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["strategy", "modalities", "variant", "split", *names])
        for r in rows:
            w.writerow(
                [r["strategy"], r["modalities"], r["variant"], r["split"]]
                + ["" if r["per_class"][c] is None else f"{r['per_class'][c]:.2f}" for c in names]
            )

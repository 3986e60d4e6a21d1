"""``python -m fillsense.report SWEEP_DIR``: the paper's tables and figures from a sweep.

Reads run directories only (metrics.json, failure markers), never torch, so it works on a
sweep copied off a cluster. Writes report.md, table.csv, per_class.csv, per_class.png and
one confusion_<strategy>.png per strategy into SWEEP_DIR and prints the main table."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from fillsense.atomic import atomic_path, write_text
from fillsense.plots import confusion_figure

# Table 1 of the paper: validation accuracy over ten runs (mean, std), in %.
PAPER = {
    "tactile": (74.9, 2.2),
    "proprio": (43.3, 1.4),
    "vision": (60.9, 8.2),
    "hard_vote": (65.4, 5.8),
    "soft_vote": (83.5, 4.9),
    "mid_fusion": (90.6, 3.7),
    "sensor_fusion": (82.8, 6.8),
}
ORDER = ["tactile", "proprio", "vision", "hard_vote", "soft_vote", "mid_fusion", "sensor_fusion"]
FAILURE_MARKER = "FAILED.txt"


class ReportError(ValueError):
    pass


def collect(sweep: Path) -> tuple[list[dict[str, Any]], list[dict[str, str]]]:
    runs, failed = [], []
    for path in sorted(sweep.rglob("metrics.json")):
        m = json.loads(path.read_text())
        m["run_dir"] = str(path.parent.relative_to(sweep))
        runs.append(m)
    for path in sorted(sweep.rglob(FAILURE_MARKER)):
        if not (path.parent / "metrics.json").exists():
            text = path.read_text().strip().splitlines()
            failed.append(
                {"run_dir": str(path.parent.relative_to(sweep)), "error": text[-1] if text else "?"}
            )
    return runs, failed


def _paper(strategy: str, modalities: list[str]) -> tuple[float, float] | None:
    """The paper's number, where the run fuses what the paper fused (all three senses)."""
    if strategy in ("vision", "tactile", "proprio") or sorted(modalities) == [
        "proprio",
        "tactile",
        "vision",
    ]:
        return PAPER.get(strategy)
    return None


def _group_key(m: dict, vary_modalities: bool) -> tuple[str, str]:
    return m["strategy"], "+".join(m["modalities"]) if vary_modalities else ""


def summarise(runs: list[dict]) -> tuple[list[dict], bool]:
    by_strategy = defaultdict(set)
    for m in runs:
        by_strategy[m["strategy"]].add(tuple(m["modalities"]))
    vary = any(len(v) > 1 for v in by_strategy.values())
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for m in runs:
        groups[_group_key(m, vary)].append(m)

    def order(key):
        s, mods = key
        return (ORDER.index(s) if s in ORDER else len(ORDER), s, mods)

    rows = []
    for key in sorted(groups, key=order):
        ms = groups[key]
        acc = np.array([m["accuracy"] for m in ms]) * 100
        names = ms[0]["class_names"]
        per = {c: float(np.mean([m["per_class_accuracy"][c] for m in ms]) * 100) for c in names}
        cm = np.sum([np.array(m["confusion_matrix"]) for m in ms], axis=0)
        und = [m["undecided_rate"] for m in ms if m.get("undecided_rate") is not None]
        rows.append(
            {
                "strategy": key[0],
                "modalities": key[1],
                "n_runs": len(ms),
                "mean": float(acc.mean()),
                "std": float(acc.std(ddof=1)) if len(ms) > 1 else 0.0,
                "seeds": sorted(m["seed"] for m in ms),
                "paper": _paper(key[0], ms[0]["modalities"]),
                "per_class": per,
                "class_names": names,
                "confusion": cm,
                "undecided": float(np.mean(und)) * 100 if und else None,
            }
        )
    return rows, vary


def main_table(rows: list[dict], vary: bool) -> str:
    head = (
        f"{'strategy':<15}"
        + (f"{'modalities':<24}" if vary else "")
        + f"{'accuracy %':>16}{'runs':>6}{'paper %':>16}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        paper = f"{r['paper'][0]:.1f} ± {r['paper'][1]:.1f}" if r["paper"] else "-"
        lines.append(
            f"{r['strategy']:<15}"
            + (f"{r['modalities']:<24}" if vary else "")
            + f"{r['mean']:>9.1f} ± {r['std']:<4.1f}{r['n_runs']:>6}{paper:>16}"
        )
    return "\n".join(lines)


def _plots(sweep: Path, rows: list[dict]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    written = []
    names = rows[0]["class_names"]
    fig, ax = plt.subplots(figsize=(max(9, 1.6 * len(names)), 4.5))
    width = 0.8 / len(rows)
    for i, r in enumerate(rows):
        label = r["strategy"] + (f" ({r['modalities']})" if r["modalities"] else "")
        ax.bar(
            np.arange(len(names)) + i * width,
            [r["per_class"][c] for c in names],
            width,
            label=label,
        )
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=20)
    ax.set_ylabel("validation accuracy %")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("accuracy per class, mean over runs")
    fig.tight_layout()
    with atomic_path(sweep / "per_class.png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    written.append("per_class.png")
    for r in rows:
        tag = r["strategy"] + (f"_{r['modalities']}" if r["modalities"] else "")
        fig = confusion_figure(
            r["confusion"],
            names,
            show="fraction",
            title=f"{tag}: summed over {r['n_runs']} runs, row-normalised",
        )
        name = f"confusion_{tag}.png"
        with atomic_path(sweep / name) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        written.append(name)
    return written


def report(sweep: Path, plots: bool = True) -> str:
    if not sweep.is_dir():
        raise ReportError(f"{sweep}: no such sweep directory")
    runs, failed = collect(sweep)
    if not runs:
        raise ReportError(
            f"{sweep}: no finished run (no metrics.json below it)"
            + (f"; {len(failed)} failed runs" if failed else "")
        )
    rows, vary = summarise(runs)
    names = rows[0]["class_names"]
    table = main_table(rows, vary)
    with atomic_path(sweep / "table.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "strategy",
                "modalities",
                "mean_accuracy",
                "std_accuracy",
                "n_runs",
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
                    f"{r['mean']:.2f}",
                    f"{r['std']:.2f}",
                    r["n_runs"],
                    *(r["paper"] or ("", "")),
                    "" if r["undecided"] is None else f"{r['undecided']:.2f}",
                ]
            )
    with atomic_path(sweep / "per_class.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["strategy", "modalities", *names])
        for r in rows:
            w.writerow(
                [r["strategy"], r["modalities"], *[f"{r['per_class'][c]:.2f}" for c in names]]
            )
    images = _plots(sweep, rows) if plots else []
    md = [
        f"# Sweep report: {sweep.name}",
        "",
        f"{len(runs)} finished runs, {len(failed)} failed.",
        "",
        "## Validation accuracy (mean ± std over runs; the paper's Table 1 beside)",
        "",
        "| strategy |" + (" modalities |" if vary else "") + " accuracy % | runs | paper % |",
        "|---|" + ("---|" if vary else "") + "---|---|---|",
    ]
    for r in rows:
        paper = f"{r['paper'][0]:.1f} ± {r['paper'][1]:.1f}" if r["paper"] else "-"
        md.append(
            f"| {r['strategy']} |"
            + (f" {r['modalities']} |" if vary else "")
            + f" {r['mean']:.1f} ± {r['std']:.1f} | {r['n_runs']} | {paper} |"
        )
    md += [
        "",
        "## Accuracy per class (%)",
        "",
        "| strategy | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for r in rows:
        tag = r["strategy"] + (f" ({r['modalities']})" if r["modalities"] else "")
        md.append(f"| {tag} | " + " | ".join(f"{r['per_class'][c]:.1f}" for c in names) + " |")
    und = [r for r in rows if r["undecided"] is not None]
    if und:
        md += ["", "## Hard vote: undecided (ties, counted as wrong)", ""]
        md += [
            f"- {r['strategy']} {r['modalities']}: {r['undecided']:.1f} % of samples" for r in und
        ]
    md += ["", "## Failed runs", ""]
    md += [f"- `{f['run_dir']}`: {f['error']}" for f in failed] or ["none"]
    if images:
        md += ["", "## Figures", ""] + [f"![{i}]({i})" for i in images]
    write_text(sweep / "report.md", "\n".join(md) + "\n")
    failed_lines = [f"FAILED {f['run_dir']}: {f['error']}" for f in failed]
    return "\n".join([table, *failed_lines])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.report", description=__doc__)
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--no-plots", action="store_true", help="tables only")
    args = ap.parse_args(argv)
    try:
        print(report(args.sweep_dir, plots=not args.no_plots))
    except ReportError as e:
        print(f"fillsense.report: error: {e}", file=sys.stderr)
        return 2
    print(f"\nwritten: {args.sweep_dir / 'report.md'}, table.csv, per_class.csv, PNGs")
    return 0


if __name__ == "__main__":
    sys.exit(main())

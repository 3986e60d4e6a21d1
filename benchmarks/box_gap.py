"""What the vision crop's box source costs: each source against the annotated boxes.

    python benchmarks/box_gap.py [--dataset DIR] [--out DIR] [--seeds 100-109]
        [--strategies vision,mid_fusion] [--sources annotations,tf,fixed] [OVERRIDE ...]

On a dataset with box annotations and the robot's frames (make demo's), for each box source
of ``data.streams.vision.box``: ``fillsense.ingest``, then ``fillsense.train -m`` with
make demo's recipe (``experiment=demo``), whole lifts held out and the causal rules (the
robot's), one sweep over ``--strategies`` and ``--seeds``. The ``fixed`` box of a seed is the
union of its training lifts' annotated boxes (``Boxes.union``), the rule for a camera that
does not move, so a seed's fixed box is a sweep of its own. OVERRIDEs (Hydra's, such as
``data.preprocess.image_size=128``) go to every ingestion and training.

Then each source's runs against the annotations' of the same seed and strategy, paired by
seed (``reporting.paired.paired_difference``): per sample (metrics.json's ``accuracy``) and
per lift (``lift_accuracy``), the mean difference in points and its standard error. Writes
OUT/gap.md and OUT/gap.csv, and prints the table. Every sweep resumes: a second call trains
only what did not finish (the store under OUT is shared, so the fingertip and joint nets train
once for all sources).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from fillsense.ingest.annotations import Boxes
from fillsense.reporting.paired import paired_difference
from fillsense.rundir.scan import collect

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("annotations", "tf", "fixed")
METRICS = {"accuracy": "per sample", "lift_accuracy": "per lift"}
BOX = "data.streams.vision.box"


def seeds_of(text: str) -> list[int]:
    """``100-109`` or ``100,101``: the seeds."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def fixed_box(split: dict, boxes: Boxes) -> list[float]:
    """A seed's fixed box: the union of the annotated boxes of every recording its split
    trains on (all but ``val_recordings``)."""
    return [round(v, 2) for v in boxes.union(boxes.recordings() - set(split["val_recordings"]))]


def _cli(module: str, *args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO)
    if proc.returncode:
        sys.exit(f"box_gap: {module} {' '.join(args)} failed (exit status {proc.returncode})")


def run_source(args, source: str, extra: list[str], out: Path, seeds, box=None) -> Path:
    """One source's ingestion and sweep (``box``: the fixed box); its sweep folder."""
    name = source if box is None else f"fixed_{seeds[0]}"
    data = [
        f"data.dataset_dir={args.dataset}",
        f"data.cache_dir={out / 'cache'}",
        "data.causal=true",
        f"{BOX}.source={source}",
        *([f"{BOX}.fixed.box=[{','.join(str(v) for v in box)}]"] if box is not None else []),
        *extra,
    ]
    _cli("fillsense.ingest", *data, f"hydra.run.dir={out / 'logs' / name}")
    sweep = out / name
    _cli(
        "fillsense.train",
        "-m",
        "experiment=demo",
        "data.split.method=recording",
        f"strategy={args.strategies}",
        f"seed={','.join(str(s) for s in seeds)}",
        f"store_dir={out / 'store'}",
        f"hydra.sweep.dir={sweep}",
        *data,
    )
    return sweep


def gap_rows(runs: dict[str, list[dict]], strategies: list[str]) -> list[dict]:
    """Each source's (``runs``: metrics.json of its runs, by source) difference from the
    annotations, by strategy and figure, paired by seed."""
    rows = []
    for strategy in strategies:
        as_row = {
            s: {"runs": [m for m in ms if m["strategy"] == strategy], "lifts_held_out": True}
            for s, ms in runs.items()
        }
        for source, row in as_row.items():
            if not row["runs"]:
                continue
            for metric in METRICS:
                values = [100 * m[metric] for m in row["runs"] if m.get(metric) is not None]
                diff = None
                if source != "annotations":
                    diff = paired_difference(row, as_row["annotations"], metric)
                rows.append(
                    {
                        "strategy": strategy,
                        "source": source,
                        "metric": METRICS[metric],
                        "mean": float(np.mean(values)),
                        "std": float(np.std(values, ddof=1)) if len(values) > 1 else None,
                        "n_seeds": len(values),
                        "delta": diff["delta"] if diff else None,
                        "se": diff["se"] if diff else None,
                    }
                )
    return rows


def _pm(v, e) -> str:
    return "" if v is None else f"{v:+.1f}" + ("" if e is None else f" ± {e:.1f}")


def gap_md(rows: list[dict]) -> list[str]:
    """The table: mean ± std over seeds, and the paired difference from the annotations."""
    out = [
        "| strategy | figure | source | accuracy (mean ± std) | seeds | minus annotations (± SE) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        std = "" if r["std"] is None else f" ± {r['std']:.1f}"
        out.append(
            f"| {r['strategy']} | {r['metric']} | {r['source']} | {r['mean']:.1f}{std} "
            f"| {r['n_seeds']} | {_pm(r['delta'], r['se'])} |"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "box_gap")
    ap.add_argument("--seeds", default="100-109")
    ap.add_argument("--strategies", default="vision,mid_fusion")
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for every ingestion and run")
    args = ap.parse_args()
    sources, seeds = args.sources.split(","), seeds_of(args.seeds)
    if sources[0] != "annotations" or not set(sources) <= set(SOURCES):
        sys.exit(f"box_gap: --sources starts with annotations, of {SOURCES}; got {sources}")
    out = args.out.resolve()
    runs: dict[str, list[dict]] = {}
    for source in sources:
        if source != "fixed":
            runs[source] = collect(run_source(args, source, args.overrides, out, seeds))[0]
            continue
        boxes, runs[source] = Boxes.load(args.dataset / "annotations.json"), []
        for seed in seeds:
            vision = [m for m in runs["annotations"] if m["seed"] == seed]
            split = json.loads(
                (out / "annotations" / vision[0]["run_dir"] / "split.json").read_text()
            )
            box = fixed_box(split, boxes)
            print(f"box_gap: seed {seed}'s fixed box {box}", flush=True)
            sweep = run_source(args, "fixed", args.overrides, out, [seed], box=box)
            runs[source] += collect(sweep)[0]
    rows = gap_rows(runs, args.strategies.split(","))
    md = gap_md(rows)
    (out / "gap.md").write_text("\n".join(md) + "\n")
    with open(out / "gap.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print("\n".join(md))


if __name__ == "__main__":
    main()

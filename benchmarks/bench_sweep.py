"""The paper sweep's compute with the unimodal model store against training every strategy
from scratch, in the same run: the 7 strategies of ``experiment=paper`` for each seed, run one
job at a time (so wall time is compute), once sharing one store and once with a store per run
(each strategy trains every net it uses itself).

    python benchmarks/bench_sweep.py [--dataset DIR] [--seeds N] [--image-size PX]
        [--stacking cross_fit in_sample]

Nothing is shared across seeds, so the ratio for 1 seed is the ratio for 10.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _sweep(work: Path, common: list[str], store: Path | None) -> tuple[float, int, int]:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fillsense.train",
            "-m",
            "experiment=paper",
            f"hydra.sweep.dir={work}",
            # no store: one inside each run directory, so every strategy trains its own nets
            f"store_dir={store or '${hydra:runtime.output_dir}/store'}",
            *common,
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"bench_sweep: the sweep failed:\n{proc.stderr[-3000:]}")
    runs = len(list(work.rglob("metrics.json")))
    nets = len(list(store.glob("*.pt") if store else work.rglob("store/*.pt")))
    return dt, runs, nets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    ap.add_argument("--cache", type=Path, default=REPO / "data" / "cache")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--stacking", nargs="+", default=["cross_fit", "in_sample"])
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "sweep.json")
    args = ap.parse_args()
    if not (args.dataset / "manifest.csv").exists():
        sys.exit(
            f"bench_sweep: no dataset in {args.dataset}; run make demo first or pass --dataset"
        )
    data = [
        f"data.dataset_dir={args.dataset}",
        f"data.cache_dir={args.cache}",
        f"data.preprocess.image_size={args.image_size}",
    ]
    # the cache is built before the clock starts: both sweeps read the same one
    subprocess.run(
        [
            sys.executable,
            "-m",
            "fillsense.ingest",
            *data,
            "hydra.run.dir=/tmp/fillsense-bench-ingest",
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    common = [*data, f"hydra.sweeper.params.seed='range(0,{args.seeds})'"]
    tmp = Path(tempfile.mkdtemp(prefix="fillsense-bench-sweep-"))
    rows = []
    # cross_fit (ours) trains fold nets that only mid fusion uses; in_sample is the paper's
    for stacking in args.stacking:
        extra = [*common, f"stacking={stacking}"]
        t_store, runs, nets_store = _sweep(
            tmp / stacking / "store_sweep", extra, tmp / stacking / "store"
        )
        t_scratch, _, nets_scratch = _sweep(tmp / stacking / "scratch_sweep", extra, None)
        rows.append(
            {
                "stacking": stacking,
                "runs": runs,
                "with_store_s": t_store,
                "from_scratch_s": t_scratch,
                "nets_trained_with_store": nets_store,
                "nets_trained_from_scratch": nets_scratch,
                "compute_ratio": t_scratch / t_store,
            }
        )
    res = {"seeds": args.seeds, "image_size": args.image_size, "sweeps": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(
        f"{f'paper sweep ({args.seeds} seeds, {args.image_size} px), one job at a time':<52}"
        f"{'store':>10}{'scratch':>10}{'ratio':>8}"
    )
    for r in rows:
        print(
            f"{'  seconds, ' + str(r['runs']) + ' runs, ' + r['stacking'] + ' stacking':<52}"
            f"{r['with_store_s']:>10.0f}{r['from_scratch_s']:>10.0f}{r['compute_ratio']:>8.2f}"
        )
        print(
            f"{'  unimodal nets trained':<52}{r['nets_trained_with_store']:>10}"
            f"{r['nets_trained_from_scratch']:>10}"
        )
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

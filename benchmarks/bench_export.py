"""Latency of an exported strategy against the torch path it was exported from, same process.

    python benchmarks/bench_export.py [--sweep DIR] [--out results.json]

For each strategy of the sweep (make demo's, by default the one bench_demo.py leaves), its
best run with lifts held out is exported to ONNX; one sample (the cache's format, random
values) goes through onnxruntime and through ``run.module.evaluate`` after ``to_batch``
(the normalisation the export holds), one thread each. p50 and p99 over 300 calls after
20 untimed ones; the ratio is torch's p50 over onnxruntime's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
STRATEGIES = ("vision", "tactile", "proprio", "soft_vote", "mid_fusion", "sensor_fusion")
CALLS, WARM = 300, 20


def _latency(call) -> tuple[float, float]:
    for _ in range(WARM):
        call()
    times = []
    for _ in range(CALLS):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return float(np.percentile(times, 50)) * 1e3, float(np.percentile(times, 99)) * 1e3


def main() -> None:
    from fillsense.data.datamodule import to_batch
    from fillsense.deploy import ExportedModel, export_run
    from fillsense.rundir.load import load_run

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sweep", type=Path, default=REPO / "outputs/bench/demo/outputs/sweeps/demo")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "export.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for strategy in STRATEGIES:
            run = load_run(args.sweep, strategy)
            export_run(run, "onnx", Path(tmp) / strategy)
            exported = ExportedModel(Path(tmp) / strategy)
            g = np.random.default_rng(0)
            sample = {}
            for m in run.modalities:
                dims = run.info["dims"][m]
                sample[m] = (
                    g.integers(0, 256, (1, *dims)).astype(np.uint8)
                    if len(dims) == 3
                    else g.standard_normal((1, *dims)).astype(np.float32)
                )
            images = [m for m in run.modalities if len(run.info["dims"][m]) == 3]

            def through_torch(run=run, sample=sample, images=images):
                with torch.no_grad():
                    run.module.evaluate(to_batch(sample, run.norm, images))

            t_torch = _latency(through_torch)
            t_ort = _latency(lambda exported=exported, sample=sample: exported(sample))
            rows.append({"strategy": strategy, "torch_ms": t_torch, "onnxruntime_ms": t_ort})
    res = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, 1 thread",
        "sweep": str(args.sweep),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    head = "export latency, one sample, ms (p50 / p99)"
    print(f"{head:<44}{'onnxruntime':>16}{'torch':>16}{'ratio':>8}")
    for r in rows:
        ort, pt = r["onnxruntime_ms"], r["torch_ms"]
        print(
            f"{r['strategy']:<44}{f'{ort[0]:.3f} / {ort[1]:.3f}':>16}"
            f"{f'{pt[0]:.3f} / {pt[1]:.3f}':>16}{pt[0] / ort[0]:>8.2f}"
        )
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

"""Latency of the live classifier (``fillsense.stream.LiftClassifier``) against the time a
robot has: per message against the period of the fastest topic, per sample against the
lead sense's sample period.

    python benchmarks/bench_stream.py [--dataset DIR] [--work DIR] [--sizes 64 256]

For each image size, the demo dataset is ingested and every strategy trained for one epoch
(seed 0, lifts held out; latency does not depend on the weights). One validation recording
is then fed to each strategy's classifier message by message, as fast as it takes them. A
message's latency is its ``feed`` call; a sample's is the call that completed it (the JPEG
decode, the crop and the net). The budgets come from the recording: the fastest topic's
median period, and the lead sense's (the camera's period x ``every_nth``). p50 and p99 over
the recording's messages and samples, one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
STRATEGIES = (
    "vision",
    "tactile",
    "proprio",
    "hard_vote",
    "soft_vote",
    "product_vote",
    "mid_fusion",
    "sensor_fusion",
    "temporal",
    "ensemble",
)


def _train(dataset: Path, work: Path, size: int, strategy: str) -> Path:
    from fillsense.apps.train import run
    from fillsense.strategies.config import strategy_of
    from fillsense.utils.compose import compose_config

    overrides = [
        f"strategy={strategy}",
        f"data.dataset_dir={dataset}",
        f"data.cache_dir={work / 'cache'}",
        f"data.preprocess.image_size={size}",
        f"store_dir={work / f'store{size}'}",
        "unimodal=paper",
        "unimodal.vision.epochs=1",
        "unimodal.tactile.epochs=1",
        "unimodal.proprio.epochs=1",
        "++stacking.folds=2",
        "data.split.method=recording",
    ]
    own = compose_config("train", overrides).strategy
    if strategy_of(own).trains:
        overrides.append("strategy.epochs=1")
    if own.get("frame_epochs"):  # a sequential kind's frame epochs before its lift epochs
        overrides.append("strategy.frame_epochs=0")
    for member in own.get("fusions") or {}:  # the ensemble's fusion members
        overrides.append(f"strategy.fusions.{member}.epochs=1")
    run_dir = work / f"{strategy}_{size}"
    if not (run_dir / "metrics.json").exists():
        run(compose_config("train", overrides), run_dir)
    return run_dir


def _periods(bag: Path, topics: list[str]) -> dict[str, float]:
    from fillsense.bags.reader import Bag

    stamps: dict[str, list[int]] = {t: [] for t in topics}
    for topic, t, _, _ in Bag(bag).messages(topics, lazy=topics):
        stamps[topic].append(t)
    return {t: float(np.median(np.diff(s))) / 1e6 for t, s in stamps.items() if len(s) > 1}


def _latencies(run_dir: Path, dataset: Path) -> dict:
    from fillsense.bags.reader import Bag
    from fillsense.deploy.stream import LiftClassifier

    rec = json.loads((run_dir / "split.json").read_text())["val_recordings"][0]
    bag = dataset / "recordings" / rec
    clf = LiftClassifier.from_run(run_dir, boxes=dataset / "annotations.json")
    clf.reset(rec)
    lazy = list(clf.engine.cameras)
    messages = list(Bag(bag).messages(clf.topics, time_base=clf.settings.time_base, lazy=lazy))
    per_message, per_sample = [], []
    for topic, t, _, msg in messages:
        t0 = time.perf_counter()
        done = clf.feed(topic, t, msg)
        dt = (time.perf_counter() - t0) * 1e3
        per_message.append(dt)
        per_sample += [dt] * len(done)
    periods = _periods(bag, clf.topics)
    lead = clf.settings.lead
    if lead in clf.settings.images:
        camera = clf.settings.images[lead]
        lead_ms = periods[camera.topic] * camera.every_nth
    else:
        lead_ms = periods[clf.settings.sources[lead][0].topic]
    pct = lambda x: [float(np.percentile(x, 50)), float(np.percentile(x, 99))]  # noqa: E731
    return {
        "messages": len(per_message),
        "samples": len(per_sample),
        "per_message_ms": pct(per_message),
        "per_sample_ms": pct(per_sample) if per_sample else [float("nan")] * 2,
        "fastest_topic_ms": min(periods.values()),
        "lead_period_ms": lead_ms,
    }


def main() -> None:
    from fillsense.ingest import ingest, ingest_settings, parse_data_config
    from fillsense.utils.compose import data_config

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "outputs/bench/demo/data/simulated/demo")
    ap.add_argument("--work", type=Path, default=REPO / "outputs" / "bench" / "stream")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "stream.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for size in args.sizes:
        cfg = data_config(args.dataset, args.work / "cache", [f"data.preprocess.image_size={size}"])
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
        for strategy in STRATEGIES:
            row = _latencies(_train(args.dataset, args.work, size, strategy), args.dataset)
            rows.append({"strategy": strategy, "size": size, **row})
            print(f"measured {strategy} at {size} px", flush=True)
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, 1 thread", "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    head = "stream latency, ms (p50 / p99)"
    print(
        f"{head:<30}{'per message':>16}{'budget':>8}{'ratio':>7}"
        f"{'per sample':>18}{'budget':>8}{'ratio':>7}"
    )
    for r in rows:
        m, s = r["per_message_ms"], r["per_sample_ms"]
        name = f"{r['strategy']} {r['size']} px"
        print(
            f"{name:<30}"
            f"{f'{m[0]:.2f} / {m[1]:.2f}':>16}{r['fastest_topic_ms']:>8.1f}"
            f"{m[1] / r['fastest_topic_ms']:>7.2f}"
            f"{f'{s[0]:.2f} / {s[1]:.2f}':>18}{r['lead_period_ms']:>8.1f}"
            f"{s[1] / r['lead_period_ms']:>7.2f}"
        )
    print(f"saved {args.out}  (ratio: p99 over the budget; below 1 keeps up)")


if __name__ == "__main__":
    main()

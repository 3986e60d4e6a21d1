"""The ``tf`` box source against the annotated boxes, on the frames both have.

    python benchmarks/bench_tf_boxes.py [--dataset DIR]

For every annotated frame inside its lift's held phase (the manifest's ``held_start_ns`` ..
``held_end_ns``), the box the tf source gives (``data.streams.vision.box.source=tf`` of
conf/data/simulated.yaml, offline and causal rules) against the annotator's: their IoU, the
distance of their centres in pixels, and the IoU of the square crops the net sees
(``preprocess.margin`` wider), overall and per container. Reads the dataset, writes nothing.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

import numpy as np

from fillsense.bags.reader import Bag
from fillsense.ingest import parse_data_config
from fillsense.ingest.annotations import Boxes
from fillsense.ingest.box_sources import TfBoxes, track
from fillsense.ingest.images import square_crop
from fillsense.utils.compose import data_config

REPO = Path(__file__).resolve().parents[1]


def iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    args = ap.parse_args()
    ds = args.dataset
    cfg = parse_data_config(data_config(ds, ds / "unused", ["data.streams.vision.box.source=tf"]))
    box = cfg.streams["vision"].box
    margin = cfg.preprocess.margin
    annotated = Boxes.load(ds / "annotations.json")
    rows: dict[str, list] = {"offline": [], "causal": []}
    kinds: dict[str, list] = {}
    dropped: dict[str, Counter] = {"offline": Counter(), "causal": Counter()}
    with open(ds / "manifest.csv") as f:
        manifest = list(csv.DictReader(f))
    for r in manifest:
        rec = r["recording"]
        tr = track(TfBoxes(box.settings), box, rec, cfg.sync.slop_ms * 1e6, live=False)
        for topic, _, _, msg in Bag(ds / "recordings" / rec).messages(sorted(tr.topics)):
            tr.observe(topic, msg)
        tr.done = True
        w, h = annotated.frame_size(rec)
        for t, b in zip(*annotated._by[rec], strict=True):
            if not int(r["held_start_ns"]) <= t <= int(r["held_end_ns"]):
                continue
            for rule in rows:
                got = tr.box(int(t), causal=rule == "causal")
                if isinstance(got, str):
                    dropped[rule][got] += 1
                    continue
                centre = np.add(got[:2], np.divide(got[2:], 2)) - (b[:2] + b[2:] / 2)
                a, c = square_crop(got, w, h, margin), square_crop(tuple(b), w, h, margin)
                crops = iou((a[0], a[1], a[2], a[2]), (c[0], c[1], c[2], c[2]))
                row = (iou(got, b), float(np.linalg.norm(centre)), crops, a[2], c[2])
                rows[rule].append(row)
                if rule == "offline":
                    kinds.setdefault(r["container"], []).append(row)
    for rule, v in rows.items():
        x = np.array(v)
        print(
            f"{rule}: {len(x)} frames (dropped {dict(dropped[rule])}): box IoU mean "
            f"{x[:, 0].mean():.3f} (median {np.median(x[:, 0]):.3f}), centres "
            f"{x[:, 1].mean():.1f} px apart (median {np.median(x[:, 1]):.1f}, p90 "
            f"{np.percentile(x[:, 1], 90):.1f}), crop IoU {x[:, 2].mean():.3f}, crop side "
            f"{x[:, 3].mean():.0f} px (annotated {x[:, 4].mean():.0f})"
        )
    for kind, v in sorted(kinds.items()):
        x = np.array(v)
        print(
            f"  {kind}: {len(x)} frames, box IoU {x[:, 0].mean():.3f}, centres {x[:, 1].mean():.1f}"
            f" px apart, crop IoU {x[:, 2].mean():.3f}, crop side {x[:, 3].mean():.0f} px "
            f"(annotated {x[:, 4].mean():.0f})"
        )


if __name__ == "__main__":
    main()

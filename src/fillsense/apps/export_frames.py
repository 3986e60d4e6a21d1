"""``python -m fillsense.export_frames BAG [BAG ...] --out DIR``: camera frames to annotate.

Writes every n-th frame of the camera topic of each bag as ``DIR/images/<recording>/
<stamp_ns>.jpg`` and ``DIR/annotations.json``, a COCO file with those images, no annotations
and the container categories. Load both into CVAT or Label Studio, draw the container boxes and
export COCO: that file (same ``file_name`` scheme) is the dataset's ``annotations.json``.

The frames are the ones ingestion uses (``fillsense.bags.frames``): ``frame_index`` counts every
message of the camera topic in header-stamp order from 0 (equal stamps in bag order), and a
frame is exported when ``frame_index % every_nth == 0``.
``--start-s``/``--end-s`` keep only those of the frames whose header stamp lies that many
seconds after the bag's start (its first log time); the frame indices do not change.

An existing ``DIR/annotations.json`` (from an earlier export) is merged: the images of the bags
exported now are replaced, those of other recordings kept. Every file is written atomically.
Exit code 0, or 2 with a message on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2

from fillsense import __version__
from fillsense.bags.frames import every_nth_frame
from fillsense.bags.reader import Bag, BagReadError, recording_name
from fillsense.bags.spans import log_span
from fillsense.ingest.data_config import DataConfigError, parse_data_config
from fillsense.ingest.images import IMAGE_TYPES, ImageError, decode
from fillsense.utils.atomic import write_bytes
from fillsense.utils.compose import load_data_config

DEFAULT_CATEGORIES = ("bottle", "spam", "can")
JPEG_QUALITY = 95
_JPEG_MAGIC = b"\xff\xd8"


class ExportError(ValueError):
    """Something that stops the export; the message names the bag, topic or folder."""


def _jpeg(msg: Any, bag: Path, topic: str, stamp: int) -> tuple[bytes, int, int]:
    try:
        img, _ = decode(msg)
    except ImageError as e:
        raise ExportError(f"{bag}: topic {topic}, frame at stamp {stamp}: {e}") from None
    height, width = img.shape[:2]
    if hasattr(msg, "format"):  # CompressedImage: JPEG bytes go out as they came
        data = bytes(msg.data)
        if data[:2] == _JPEG_MAGIC:
            return data, width, height
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ExportError(f"{bag}: topic {topic}, frame at stamp {stamp}: JPEG encoding failed")
    return buf.tobytes(), width, height


def _open_bags(paths: Sequence[str | Path], topic: str) -> list[tuple[str, Bag]]:
    bags, seen = [], {}
    for p in paths:
        try:
            bag = Bag(p)
            bag.check_topics([topic])  # the message names the bag and the topic
        except BagReadError as e:
            raise ExportError(str(e)) from None
        if bag.topics[topic].type not in IMAGE_TYPES:
            raise ExportError(
                f"{p}: topic {topic} is {bag.topics[topic].type}, not an image "
                f"({' or '.join(IMAGE_TYPES)})"
            )
        rec = recording_name(p)
        if rec in seen:
            raise ExportError(f"{seen[rec]} and {p} are both recording {rec!r}; export one")
        seen[rec] = p
        bags.append((rec, bag))
    return bags


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".fillsense-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ExportError(f"--out {out}: cannot write there ({e.strerror})") from None


def _earlier_images(path: Path, recordings: set[str]) -> list[dict[str, Any]]:
    """Images of other recordings from an earlier export into the same folder."""
    if not path.exists():
        return []
    try:
        coco = json.loads(path.read_text())
        images, annotations = coco["images"], coco.get("annotations") or []
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ExportError(
            f"{path}: exists but is not a COCO file ({e}); choose another --out"
        ) from None
    if annotations:
        raise ExportError(
            f"{path} holds {len(annotations)} annotations; exporting would overwrite them: "
            "choose another --out"
        )
    return [im for im in images if im.get("recording") not in recordings]


def export_frames(
    bag_paths: Sequence[str | Path],
    out_dir: str | Path,
    *,
    topic: str,
    every_nth: int,
    start_s: float | None = None,
    end_s: float | None = None,
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Export the frames; returns the COCO dict written to ``out_dir/annotations.json``.
    Raises ExportError (nothing is added to annotations.json then)."""
    if not isinstance(every_nth, int) or every_nth < 1:
        raise ExportError(f"--every-nth must be an integer >= 1, got {every_nth!r}")
    if start_s is not None and end_s is not None and end_s < start_s:
        raise ExportError(f"--end-s {end_s} is before --start-s {start_s}")
    categories = [c.strip() for c in categories if c.strip()]
    if not categories or len(set(categories)) != len(categories):
        raise ExportError(f"--categories must be distinct names, got {categories}")
    bags = _open_bags(bag_paths, topic)
    out = Path(out_dir)
    _check_writable(out)
    images_dir = out / "images"
    ann_path = out / "annotations.json"
    kept = _earlier_images(ann_path, {rec for rec, _ in bags})

    # Pass 1: every bag's header stamps, so all errors come before the first file is written.
    plans = []
    for rec, bag in bags:
        try:
            stamps = [t for _, t, _, _ in bag.messages([topic], time_base="header")]
            t0 = log_span(bag)[0] if stamps and (start_s, end_s) != (None, None) else 0
        except BagReadError as e:
            raise ExportError(f"{e} (reading camera topic {topic})") from None
        chosen = every_nth_frame(stamps, every_nth)
        lo = None if start_s is None else t0 + round(start_s * 1e9)
        hi = None if end_s is None else t0 + round(end_s * 1e9)
        chosen = {
            pos: idx
            for pos, idx in chosen.items()
            if (lo is None or stamps[pos] >= lo) and (hi is None or stamps[pos] <= hi)
        }
        plans.append((rec, bag, chosen, len(stamps)))

    # Pass 2: write the chosen frames.
    new_images = []
    for rec, bag, chosen, n_frames in plans:
        rec_dir = images_dir / rec
        written: dict[int, dict[str, Any]] = {}
        try:
            rec_dir.mkdir(parents=True, exist_ok=True)
            msgs = bag.messages([topic], time_base="header")
            for pos, (_, stamp, _, msg) in enumerate(msgs):
                if pos not in chosen:
                    continue
                if stamp in written:
                    first = written[stamp]["frame_index"]
                    print(
                        f"warning: {bag.path}: topic {topic}: frames {first} and {chosen[pos]} "
                        f"have the same header stamp {stamp}; kept frame {first}",
                        file=sys.stderr,
                    )
                    continue
                data, width, height = _jpeg(msg, bag.path, topic, stamp)
                write_bytes(rec_dir / f"{stamp}.jpg", data)
                written[stamp] = {
                    "file_name": f"{rec}/{stamp}.jpg",
                    "width": width,
                    "height": height,
                    "recording": rec,
                    "stamp_ns": stamp,
                    "frame_index": chosen[pos],
                }
            # Frames of an earlier export of this recording that are not exported now.
            for old in rec_dir.glob("*.jpg"):
                if old.stem.isdigit() and int(old.stem) not in written:
                    old.unlink()
        except BagReadError as e:
            raise ExportError(f"{e} (reading camera topic {topic})") from None
        except OSError as e:
            raise ExportError(f"{rec_dir}: cannot write ({e.strerror})") from None
        new_images += sorted(written.values(), key=lambda im: im["stamp_ns"])
        log(f"{rec}: {len(written)} frames written ({n_frames} on {topic}, 1 in {every_nth})")

    images = sorted(kept + new_images, key=lambda im: (im["recording"], im["stamp_ns"]))
    coco = {
        "info": {
            "description": "fillsense frames to annotate (python -m fillsense.export_frames)",
            "version": __version__,
        },
        "images": [
            {"id": i + 1, **{k: v for k, v in im.items() if k != "id"}}
            for i, im in enumerate(images)
        ],
        "annotations": [],
        "categories": [
            {"id": i + 1, "name": name, "supercategory": "container"}
            for i, name in enumerate(categories)
        ],
    }
    try:
        write_bytes(ann_path, json.dumps(coco, indent=1).encode(), fsync=True)
    except OSError as e:
        raise ExportError(f"{ann_path}: cannot write ({e.strerror})") from None
    extra = f" ({len(kept)} of other recordings kept)" if kept else ""
    log(f"{ann_path}: {len(images)} images{extra}, categories {', '.join(categories)}")
    return coco


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fillsense.export_frames",
        description="Write every n-th camera frame of ROS 2 bags as JPEG plus a COCO file "
        "(no annotations yet) to load into CVAT or Label Studio.",
    )
    parser.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 folder or .mcap file")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument(
        "--every-nth", type=int, default=None, help="default: the data config's every_nth"
    )
    parser.add_argument("--topic", help="camera topic (default: the data config's camera's)")
    parser.add_argument(
        "--sense",
        help="the image sense whose camera to export (default: the data config's only one)",
    )
    parser.add_argument(
        "--data",
        default="simulated",
        help="data config: a name in conf/data/, or a path to a .yaml file",
    )
    parser.add_argument("--start-s", type=float, help="seconds after the bag's start")
    parser.add_argument("--end-s", type=float, help="seconds after the bag's start")
    parser.add_argument(
        "--categories",
        default=",".join(DEFAULT_CATEGORIES),
        help="comma-separated COCO category names (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    try:
        topic, every_nth = args.topic, args.every_nth
        if topic is None or every_nth is None:
            data = parse_data_config(load_data_config(args.data))
            images = [m for m in data.streams if data.sense_type(m) == "image"]
            if args.sense is not None and args.sense not in images:
                raise ExportError(
                    f"--sense {args.sense}: not an image sense of data config {args.data!r} "
                    f"({images})"
                )
            if args.sense is None and len(images) != 1:
                raise ExportError(
                    f"data config {args.data!r} has {len(images)} image senses {images}: pass "
                    "--sense, or --topic and --every-nth"
                )
            camera = data.streams[args.sense or images[0]]
            topic = topic or camera.topic
            every_nth = every_nth if every_nth is not None else camera.every_nth
        export_frames(
            args.bags,
            args.out,
            topic=topic,
            every_nth=every_nth,
            start_s=args.start_s,
            end_s=args.end_s,
            categories=args.categories.split(","),
        )
    except (ExportError, DataConfigError) as e:
        print(f"fillsense.export_frames: error: {e}", file=sys.stderr)
        return 2
    return 0

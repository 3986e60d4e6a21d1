"""``python -m fillsense.inspect PATH [PATH ...]``: what is in a bag or dataset folder, and
does it fit the data config?

For each bag: its files, time span, topics (type, count, rate, serialization) and, against the
data config (``--data``, default ``simulated``), every configured stream: present or MISSING,
and what a first message lacks. A dataset folder (one with ``recordings/``) gets a summary,
manifest/recording mismatches and one line per recording (``--verbose``: the full bag output).

Nothing is decoded except a first message of each configured topic (rates come from the
bag's metadata and the MCAP summaries). Exit code 0 when every path is readable and fits the
config, 1 otherwise, 2 for a bad command line or data config.

Library use: ``inspect_paths(paths, parse_data_config(load_data_config("simulated")))``
returns the report as a dict (what ``--json`` prints); ``format_report(report)`` renders it as
text.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from datetime import datetime, timezone
from itertools import islice
from pathlib import Path
from typing import Any

from fillsense.bags.reader import Bag, BagReadError, recording_name
from fillsense.bags.spans import file_span, metadata_span
from fillsense.ingest.data_config import DataConfig, DataConfigError, Topic, parse_data_config
from fillsense.ingest.fields import FieldError, MissingEntries, Source
from fillsense.ingest.images import IMAGE_TYPES, ImageError, decode
from fillsense.utils.compose import load_data_config

# A first message that lacks a selected name/key is compared with up to this many messages in
# all: sensors drop out of single messages, which ingestion drops and counts.
LOOKAHEAD_MESSAGES = 10
NO_CONFIG = "none"


# ---------------------------------------------------------------- bags


def iso_utc(ns: int) -> str:
    t = datetime.fromtimestamp(ns // 1_000_000_000, tz=timezone.utc)  # noqa: UP017 - py310
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns % 1_000_000_000 // 1_000_000:03d}Z"


def _first_messages(bag: Bag, topic: str) -> Iterator[Any]:
    """Decoded messages of ``topic`` from the start, read lazily; the file is closed after."""
    gen = bag.messages([topic], time_base="log")
    try:
        for _, _, _, msg in gen:
            yield msg
    finally:
        gen.close()


def _lacks(src: Source, msg: Any) -> list[str]:
    missing = src.missing_in(msg)
    if missing:
        return missing
    try:
        src.extract(msg)
    except MissingEntries:
        return ["a selected entry is incomplete (e.g. an empty velocity/effort array)"]
    except FieldError as e:
        return [str(e)]
    return []


def _check_stream(
    bag: Bag, stream: Topic, time_base: str | None, decode_first: bool = True
) -> dict[str, Any]:
    info = bag.topics.get(stream.topic)
    out: dict[str, Any] = {
        "stream": stream.name,
        "topic": stream.topic,
        "present": info is not None,
        "type": info.type if info else None,
        "count": info.count if info else 0,
        "checked": decode_first,  # a first message was decoded
        "missing": [],
        "problems": [],
        "notes": [],
    }
    problems = out["problems"]
    if info is None:
        problems.append("MISSING")
        return out
    if stream.source is None and info.type not in IMAGE_TYPES:
        problems.append(f"type {info.type} is not an image (expected one of {list(IMAGE_TYPES)})")
        return out
    if info.serialization_format != "cdr":
        problems.append(f"serialized as {info.serialization_format!r}, not cdr")
        return out
    if not decode_first:
        return out
    messages = _first_messages(bag, stream.topic)
    try:
        msg = next(messages, None)
        if msg is None:
            problems.append("no messages")
            return out
        if time_base == "header" and not hasattr(getattr(msg, "header", None), "stamp"):
            problems.append("no header.stamp (time_base is header; use time_base: log)")
        if stream.source is None:
            img, _ = decode(msg)
            out["image"] = {
                "format": msg.format if hasattr(msg, "format") else msg.encoding,
                "width": int(img.shape[1]),
                "height": int(img.shape[0]),
            }
            return out
        missing = _lacks(stream.source, msg)
        first = list(missing)
        for later in islice(messages, LOOKAHEAD_MESSAGES - 1):
            if not missing:
                break
            missing = [m for m in missing if m in _lacks(stream.source, later)]
        if set(first) - set(missing):
            out["notes"].append(
                f"the first message lacks {sorted(set(first) - set(missing))}, a later one has "
                "it (a dropout; such messages are dropped)"
            )
        out["missing"] = missing
        problems.extend(f"lacks {m}" for m in missing)
        if not missing:
            out["width"] = int(stream.source.extract(msg).size) if not first else None
    except (BagReadError, ImageError) as e:
        problems.append(str(e))
    finally:
        messages.close()
    return out


def _prefix(stream_report: dict[str, Any]) -> str:
    return f"{stream_report['stream']} ({stream_report['topic']}): "


def inspect_bag(path: str | Path, data: DataConfig | None = None) -> dict[str, Any]:
    """Report on one bag (a rosbag2 folder or a bare ``.mcap``); never raises BagReadError:
    what cannot be read is in ``problems`` (and ``error`` when the bag cannot be opened)."""
    path = Path(path)
    rep: dict[str, Any] = {
        "kind": "bag",
        "path": str(path),
        "recording": recording_name(path),
        "ok": False,
        "error": None,
        "problems": [],
    }
    try:
        bag = Bag(path)
    except BagReadError as e:
        rep["error"] = str(e)
        rep["problems"].append(str(e))
        return rep
    problems: list[str] = rep["problems"]
    files = [{"name": p.name, "bytes": p.stat().st_size} for p in bag.files]
    rep["files"] = files
    rep["bytes"] = sum(f["bytes"] for f in files)
    spans, file_errors, cut = [], [], False
    for p in bag.files if bag.storage == "mcap" else []:  # sqlite3: metadata.yaml's span
        try:
            spans.append(file_span(p))
        except BagReadError as e:
            if bag.has_summary(p):
                file_errors.append(str(e))
            else:
                cut = True  # truncated: what ingestion does, its valid prefix is read
    if cut and not file_errors:
        try:
            readable = [t.name for t in bag.topics.values() if t.serialization_format == "cdr"]
            times = [lt for _, _, lt, _ in bag.messages(readable, time_base="log")]
            if times:
                spans.append((min(times), max(times)))
        except BagReadError as e:
            file_errors.append(str(e))
    rep["truncated"] = bag.truncated
    rep["warnings"] = bag.damage()
    problems += file_errors
    spans = [s for s in spans if s is not None]
    span = (min(s[0] for s in spans), max(s[1] for s in spans)) if spans else metadata_span(bag)
    seconds = (span[1] - span[0]) / 1e9 if span else None
    rep.update(
        start_ns=span[0] if span else None,
        end_ns=span[1] if span else None,
        start=iso_utc(span[0]) if span else None,
        end=iso_utc(span[1]) if span else None,
        duration_s=seconds,
    )
    rep["topics"] = []
    for t in bag.topics.values():
        rep["topics"].append(
            {
                "name": t.name,
                "type": t.type,
                "count": t.count,
                "rate_hz": t.count / seconds if seconds else None,
                "serialization_format": t.serialization_format,
            }
        )
        try:
            bag.check_topics([t.name])
        except BagReadError as e:
            problems.append(str(e))
    rep["streams"] = []
    for stream in data.topics() if data else []:
        s = _check_stream(bag, stream, data.time_base, decode_first=not file_errors)
        rep["streams"].append(s)
        problems.extend(_prefix(s) + p for p in s["problems"])
    rep["problems"] = list(dict.fromkeys(problems))  # same message via two checks: once
    rep["ok"] = not rep["problems"]
    return rep


# ---------------------------------------------------------------- datasets


def is_dataset(path: str | Path) -> bool:
    return (Path(path) / "recordings").is_dir()


def _bag_paths(rec_dir: Path) -> list[Path]:
    return sorted(
        p
        for p in rec_dir.iterdir()
        if not p.name.startswith(".") and (p.is_dir() or p.suffix == ".mcap")
    )


def inspect_dataset(path: str | Path, data: DataConfig | None = None) -> dict[str, Any]:
    """Report on a dataset folder: recordings/, manifest.csv, annotations.json."""
    path = Path(path)
    problems: list[str] = []
    bag_paths = _bag_paths(path / "recordings")
    names = [recording_name(p) for p in bag_paths]

    rows: list[dict[str, str]] = []
    manifest = path / "manifest.csv"
    if manifest.exists():
        with open(manifest, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            if "recording" not in (reader.fieldnames or []):
                problems.append(f"{manifest}: no 'recording' column")
                rows = []
    else:
        problems.append(f"{manifest}: missing")
    listed = [r["recording"] for r in rows]
    labels = Counter(r.get("label") or "?" for r in rows)
    class_names = list(data.class_names) if data else []
    if class_names and (unknown := sorted(set(labels) - set(class_names))):
        problems.append(f"{manifest}: labels not in the data config's class_names: {unknown}")
    order = {c: i for i, c in enumerate(class_names)}

    annotated: Counter = Counter()
    n_images = None
    # each annotated camera's boxes (their annotations files; as shipped, annotations.json)
    all_cameras = [data.streams[m] for m in data.images] if data else []
    cameras = [c for c in all_cameras if c.box.source == "annotations"]
    files = dict.fromkeys(c.box.settings.file for c in cameras)
    if not all_cameras:
        files = {"annotations.json": None}
    for name in files:
        ann = path / name
        if ann.exists():
            try:
                images = json.loads(ann.read_text())["images"]
                n_images = (n_images or 0) + len(images)
                annotated.update(str(im.get("recording", "?")) for im in images)
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                problems.append(f"{ann}: not a COCO file ({type(e).__name__}: {e})")
        elif cameras:
            problems.append(f"{ann}: missing (a camera's image sense needs container boxes)")

    unlisted = [n for n in names if n not in set(listed)]
    absent = [n for n in listed if n not in set(names)]
    dupes = sorted(n for n, c in Counter(listed).items() if c > 1)
    if unlisted:
        problems.append(f"recordings without a manifest row: {unlisted}")
    if absent:
        problems.append(f"manifest rows without a recording: {absent}")
    if dupes:
        problems.append(f"recordings listed more than once in the manifest: {dupes}")
    strays = sorted(set(annotated) - set(names))
    if strays:
        problems.append(f"annotated images of unknown recordings: {strays}")

    bags = []
    for p in bag_paths:
        rep = inspect_bag(p, data)
        rep["annotated_images"] = annotated.get(rep["recording"], 0)
        bags.append(rep)
    return {
        "kind": "dataset",
        "path": str(path),
        "ok": not problems and all(b["ok"] for b in bags),
        "recordings": len(bag_paths),
        "manifest_rows": len(rows),
        "labels": dict(sorted(labels.items(), key=lambda kv: (order.get(kv[0], len(order)), kv))),
        "annotated_images": n_images,
        "recordings_without_manifest_row": unlisted,
        "manifest_rows_without_recording": absent,
        "problems": problems,
        "bags": bags,
    }


def inspect_paths(
    paths: Sequence[str | Path], data: DataConfig | None, data_name: str | None = None
) -> dict[str, Any]:
    """Report on bags and dataset folders; ``data`` None: no stream checks."""
    items = [(inspect_dataset if is_dataset(p) else inspect_bag)(p, data) for p in paths]
    return {
        "data_config": data_name,
        "time_base": data.time_base if data else None,
        "streams": [{"stream": s.name, "topic": s.topic} for s in (data.topics() if data else [])],
        "ok": all(i["ok"] for i in items),
        "items": items,
    }


# ---------------------------------------------------------------- text


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""


def _seconds(s: float) -> str:
    return f"{s:.3f} s" if s >= 0.001 or s == 0 else f"{s * 1e9:.0f} ns"


def _rate(r: float | None) -> str:
    if r is None:
        return "-"
    return f"{r:.1f}" if r < 1e5 else f"{r:.3g}"


def _table(rows: list[list[str]], right: Iterable[int] = (), indent: str = "  ") -> list[str]:
    right = set(right)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for r in rows:
        cells = [c.rjust(widths[i]) if i in right else c.ljust(widths[i]) for i, c in enumerate(r)]
        lines.append((indent + "  ".join(cells)).rstrip())
    return lines


def _stream_line(s: dict[str, Any]) -> list[str]:
    if not s["present"]:
        return [s["stream"], s["topic"], "MISSING", "", ""]
    if "image" in s:
        im = s["image"]
        detail = f"{im['width']}x{im['height']} {im['format']!r}"
    elif s.get("width"):
        detail = f"{s['width']} values per message"
    else:
        detail = ""
    if s["problems"]:
        detail = "; ".join(s["problems"]) + (f"; {detail}" if detail else "")
    status = "PROBLEM" if s["problems"] else "ok" if s["checked"] else "present"
    return [s["stream"], s["topic"], status, s["type"], detail]


def format_bag(rep: dict[str, Any], data_name: str | None = None) -> list[str]:
    lines = [rep["path"]]
    if rep["error"]:
        return lines + [f"  ERROR: {rep['error']}"]
    files = rep["files"]
    names = ", ".join(f["name"] for f in files[:3]) + (", ..." if len(files) > 3 else "")
    lines.append(f"  files:    {len(files)}, {_size(rep['bytes'])} ({names})")
    if rep["start"]:
        lines.append(f"  time:     {rep['start']} .. {rep['end']} ({_seconds(rep['duration_s'])})")
    else:
        lines.append("  time:     unknown (no messages)")
    rows = [["topic", "type", "count", "rate Hz", "format"]]
    rows += [
        [t["name"], t["type"], str(t["count"]), _rate(t["rate_hz"]), t["serialization_format"]]
        for t in rep["topics"]
    ]
    lines += _table(rows, right=(2, 3))
    if rep["streams"]:
        lines.append(f"  data config {data_name!r}:" if data_name else "  data config:")
        lines += _table([_stream_line(s) for s in rep["streams"]], indent="    ")
        for s in rep["streams"]:
            lines += [f"    note: {s['stream']}: {n}" for n in s["notes"]]
        if any(s["present"] and not s["checked"] for s in rep["streams"]):
            lines.append("    (first messages not decoded: the bag has an unreadable file)")
    prefixes = tuple(_prefix(s) for s in rep["streams"])
    other = [p for p in rep["problems"] if not prefixes or not p.startswith(prefixes)]
    lines += [f"  ERROR: {p}" for p in other]
    lines += [f"  WARNING: {w}" for w in rep.get("warnings", [])]
    lines.append("  OK" if rep["ok"] else f"  FAILED: {len(rep['problems'])} problem(s)")
    return lines


def format_dataset(
    rep: dict[str, Any], streams: list[dict[str, str]], data_name: str | None, verbose: bool
) -> list[str]:
    labels = ", ".join(f"{k} {v}" for k, v in rep["labels"].items()) or "none"
    n_img = "no" if rep["annotated_images"] is None else rep["annotated_images"]
    lines = [
        f"dataset {rep['path']}: {rep['recordings']} recordings, {rep['manifest_rows']} manifest "
        f"rows, labels: {labels}; {n_img} annotated images",
        "  recordings without a manifest row: "
        + (", ".join(rep["recordings_without_manifest_row"]) or "none"),
        "  manifest rows without a recording: "
        + (", ".join(rep["manifest_rows_without_recording"]) or "none"),
    ]
    shown = {"recordings without", "manifest rows without"}
    lines += [f"  ERROR: {p}" for p in rep["problems"] if not any(p.startswith(s) for s in shown)]
    if verbose:
        for b in rep["bags"]:
            lines += ["", *format_bag(b, data_name)]
        return lines
    if streams:
        lines.append(
            f"  data config {data_name!r}: "
            + ", ".join(f"{s['stream']} = {s['topic']}" for s in streams)
        )
    columns = [s["stream"] for s in streams] or ["messages"]
    rows = [["recording", "duration", *columns, "annotated", "status"]]
    notes = []
    for b in rep["bags"]:
        if b["error"]:
            counts = ["-"] * max(len(streams), 1)
        elif streams:
            counts = [str(s["count"]) if s["present"] else "MISSING" for s in b["streams"]]
        else:
            counts = [str(sum(t["count"] for t in b["topics"]))]
        dur = f"{b['duration_s']:.1f} s" if b.get("duration_s") is not None else "-"
        status = "OK" if b["ok"] else f"{len(b['problems'])} problem(s)"
        if b["ok"] and b.get("truncated"):
            status = "OK (truncated)"
        rows.append([b["recording"], dur, *counts, str(b["annotated_images"]), status])
        notes += [f"    {b['recording']}: {p}" for p in b["problems"]]
        notes += [f"    {b['recording']}: WARNING: {w}" for w in b.get("warnings", [])]
    lines += _table(rows, right=range(1, len(rows[0]) - 1))
    if notes:
        lines += ["  problems and warnings:", *notes]
    return lines


def format_report(report: dict[str, Any], verbose: bool = False) -> str:
    out: list[str] = []
    for item in report["items"]:
        if out:
            out.append("")
        if item["kind"] == "dataset":
            out += format_dataset(item, report["streams"], report["data_config"], verbose)
        else:
            out += format_bag(item, report["data_config"])
    n_bad = sum(not i["ok"] for i in report["items"])
    out += ["", "all OK" if report["ok"] else f"{n_bad} of {len(report['items'])} path(s) FAILED"]
    return "\n".join(out)


# ---------------------------------------------------------------- command line


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fillsense.inspect",
        description="Show what ROS 2 bags (rosbag2 folders, .mcap files) or fillsense dataset "
        "folders hold, and check them against a data config.",
    )
    parser.add_argument("paths", nargs="+", metavar="PATH", help="bag folder, .mcap or dataset")
    parser.add_argument(
        "--data",
        default="simulated",
        help="data config: a name (conf/data/NAME.yaml) or a path to a .yaml file; default "
        "simulated; 'none': no checks",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("-v", "--verbose", action="store_true", help="datasets: every bag in full")
    args = parser.parse_args(argv)
    try:
        data = None if args.data == NO_CONFIG else parse_data_config(load_data_config(args.data))
        report = inspect_paths(args.paths, data, None if data is None else args.data)
    except DataConfigError as e:
        print(f"fillsense.inspect: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report, verbose=args.verbose))
    return 0 if report["ok"] else 1

"""One recording: stream the configured topics, keep the held phase, synchronise every sense
to the lead, preprocess the camera frames. Returns arrays and the counts of what was dropped."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fillsense.bags.reader import Bag
from fillsense.ingest.annotations import Boxes
from fillsense.ingest.config import IngestSettings
from fillsense.ingest.fields import FieldError, MissingEntries, Source
from fillsense.ingest.held import force_windows, inside
from fillsense.ingest.images import ImageError, image_size, preprocess
from fillsense.ingest.sync import match_nearest, window_mean

log = logging.getLogger(__name__)


class IngestError(ValueError):
    """A recording that cannot be ingested; the message names it and what to do."""


@dataclass
class Stream:
    source: Source
    t: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(self.t, np.int64)
        v = np.vstack(self.values) if self.values else np.zeros((0, 0))
        return t, v


def _sorted(t: np.ndarray, *rest, what: str, rec: str, warnings: list[str]):
    if len(t) > 1 and np.any(np.diff(t) < 0):
        msg = (
            f"{rec}: {what} stamps are not monotonic ({int(np.sum(np.diff(t) < 0))} steps "
            "back); sorted by stamp"
        )
        log.warning(msg)
        warnings.append(msg)
        order = np.argsort(t, kind="stable")
        return (
            t[order],
            *[r[order] if isinstance(r, np.ndarray) else [r[i] for i in order] for r in rest],
        )
    return (t, *rest)


def ingest_recording(
    bag_path: Path,
    recording: str,
    held_row: dict[str, Any] | None,
    boxes: Boxes | None,
    s: IngestSettings,
) -> tuple[dict, dict]:
    """Arrays {"lead_ns", "vision", <modality>, "stamp_<modality>"} and stats."""
    bag = Bag(bag_path)
    streams = {m: [Stream(src) for src in s.sources[m]] for m in s.sources}
    by_topic: dict[str, list[Stream]] = {}
    for ss in streams.values():
        for st in ss:
            by_topic.setdefault(st.source.topic, []).append(st)
    topics = list(by_topic) + ([s.vision_topic] if s.vision_topic else [])
    bag.check_topics(topics)

    dropped: Counter = Counter()
    warnings: list[str] = []
    frames: list[tuple[int, Any]] = []  # every n-th camera frame in arrival order
    frame_stamps: list[int] = []
    lazy = [s.vision_topic] if s.vision_topic else []
    for topic, t, _, msg in bag.messages(topics, time_base=s.time_base, lazy=lazy):
        if topic == s.vision_topic:
            if len(frame_stamps) % s.every_nth == 0:
                frames.append((t, msg))
            frame_stamps.append(t)
            continue
        for st in by_topic[topic]:
            try:
                vec = st.source.extract(msg)
            except MissingEntries:
                dropped[f"missing entries ({topic})"] += 1
                continue
            except FieldError as e:
                raise IngestError(
                    f"{bag_path}: {e} (fix the field path in the data config)"
                ) from None
            if not np.all(np.isfinite(vec)):
                dropped[f"non-finite values ({topic})"] += 1
                continue
            if st.values and len(vec) != len(st.values[0]):
                raise IngestError(
                    f"{bag_path}: topic {topic} gives vectors of {len(vec)} and "
                    f"{len(st.values[0])} values; select fixed names/keys"
                )
            st.t.append(t)
            st.values.append(vec)

    if s.vision_topic:
        fs = np.asarray(frame_stamps, np.int64)
        if len(fs) > 1 and np.any(np.diff(fs) < 0):
            # arrival order was not stamp order: pick every n-th frame by stamp, second pass
            fs_sorted = np.sort(fs)
            wanted = set(fs_sorted[:: s.every_nth].tolist())
            msg = (
                f"{recording}: camera stamps are not monotonic; sorted by stamp and "
                "read the camera topic again"
            )
            log.warning(msg)
            warnings.append(msg)
            frames = sorted(
                (
                    (t, m)
                    for _, t, _, m in bag.messages([s.vision_topic], time_base=s.time_base)
                    if t in wanted
                ),
                key=lambda f: f[0],
            )
    arrays = {}
    for m, ss in streams.items():
        for st in ss:
            t, v = st.arrays()
            if len(t) == 0:
                raise IngestError(
                    f"{bag_path}: no usable message on {st.source.topic} (dropped: {dict(dropped)})"
                )
            t, v = _sorted(t, v, what=st.source.topic, rec=recording, warnings=warnings)
            arrays[(m, st.source.topic)] = (t, v)

    windows = _held_windows(s, arrays, streams, held_row, bag_path, recording)

    # The lead: the camera's every n-th frame, else the lowest-rate selected sense.
    if s.vision_topic and s.lead == "vision":
        lead_t = np.array([t for t, _ in frames], np.int64)
        lead_key = None
    else:
        lead_mod = s.lead or min(streams, key=lambda m: len(arrays[(m, s.sources[m][0].topic)][0]))
        lead_key = (lead_mod, s.sources[lead_mod][0].topic)
        lead_t = arrays[lead_key][0]
    total = len(lead_t)
    keep = inside(lead_t, windows)
    dropped["not held"] += int((~keep).sum())
    idx = np.flatnonzero(keep)

    partners = {}
    for key, (t, _) in arrays.items():
        if key == lead_key:
            partners[key] = idx
            continue
        j = match_nearest(lead_t[idx], t, s.slop_ms * 1e6)
        ok = j >= 0
        dropped[f"no {key[1]} within {s.slop_ms:g} ms"] += int((~ok).sum())
        idx, j = idx[ok], j[ok]
        partners = {k: v[ok] for k, v in partners.items()}
        partners[key] = j

    images = None
    if s.vision_topic:
        images, good = [], []
        for pos, i in enumerate(idx):
            t, lazy_msg = frames[i]
            box = boxes.lookup(recording, t, s.box_tolerance_ms * 1e6) if boxes else None
            if box is None:
                dropped["no box"] += 1
                continue
            try:
                msg = lazy_msg.decode()
                size = image_size(msg) or boxes.frame_size(recording)
                images.append(
                    preprocess(
                        msg, box, size, out_size=s.image_size, margin=s.margin, invert=s.invert
                    )
                )
            except ImageError as e:
                dropped["undecodable image"] += 1
                log.warning("%s: frame %d dropped: %s", recording, t, e)
                continue
            good.append(pos)
        good = np.asarray(good, np.int64)
        idx = idx[good]
        partners = {k: v[good] for k, v in partners.items()}

    if len(idx) == 0:
        raise IngestError(
            f"{recording}: no sample left after filtering ({total} lead samples; "
            f"dropped: {_fmt(dropped)}); check data.held thresholds, "
            "data.sync.slop_ms and the annotations"
        )
    lead_ns = lead_t[idx]
    out: dict[str, np.ndarray] = {"lead_ns": lead_ns}
    if images is not None:
        out["vision"] = np.stack(images).astype(np.uint8)
        out["stamp_vision"] = lead_ns
    for m, ss in streams.items():
        parts = []
        for k, st in enumerate(ss):
            t, v = arrays[(m, st.source.topic)]
            j = partners[(m, st.source.topic)]
            parts.append(window_mean(v, t, t[j], s.window_ms * 1e6) if s.window_ms > 0 else v[j])
            if k == 0:
                out[f"stamp_{m}"] = t[j]
        out[m] = np.concatenate(parts, axis=1).astype(np.float32)
    for line in bag.damage():
        log.warning("%s: %s", recording, line)
        warnings.append(line)
    stats = {
        "lead": total,
        "kept": len(lead_ns),
        "dropped": {k: v for k, v in dropped.items() if v},
        "warnings": warnings,
    }
    if bag.truncated:
        stats["truncated"] = bag.truncated  # per file: valid prefix, lost tail
    return out, stats


def _fmt(dropped: Counter) -> str:
    return ", ".join(f"{k} {v}" for k, v in dropped.items() if v) or "nothing"


def _held_windows(s: IngestSettings, arrays, streams, held_row, bag_path, recording):
    h = s.held
    if h.method == "none":
        return [(np.iinfo(np.int64).min, np.iinfo(np.int64).max)]
    if h.method == "manifest":
        try:
            return [(int(held_row["held_start_ns"]), int(held_row["held_end_ns"]))]
        except (KeyError, TypeError, ValueError):
            raise IngestError(
                f"{recording}: data.held.method=manifest needs held_start_ns and "
                "held_end_ns in its manifest.csv row"
            ) from None
    t, v = arrays[(h.modality, streams[h.modality][0].source.topic)]
    windows = force_windows(t, v, h)
    if not windows:
        raise IngestError(
            f"{bag_path}: the force on {streams[h.modality][0].source.topic} "
            f"never exceeds data.held.on_threshold={h.on_threshold:g} for "
            f"{h.min_duration_s:g} s: lower the threshold, or use "
            "data.held.method=manifest"
        )
    return windows

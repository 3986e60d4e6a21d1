"""One recording, in stages: read the configured topics, pick the camera frames, find the
held phase, align every sense to the lead, crop the camera frames. Returns arrays and the
counts of what was dropped."""

from __future__ import annotations

import difflib
import logging
from collections import Counter
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from fillsense.bags.fastcdr import columns_decoder
from fillsense.bags.frames import every_nth_frame
from fillsense.bags.reader import Bag, MissingTopics, TopicRows
from fillsense.ingest.box_sources import BOX_ERRORS, NO_BOX, Tracks, crop, tracks
from fillsense.ingest.config import IngestSettings
from fillsense.ingest.fields import FieldError, MissingEntries, Source
from fillsense.ingest.held import force_windows, inside
from fillsense.ingest.images import ImageError
from fillsense.ingest.sync import match_nearest, window_mean

log = logging.getLogger(__name__)

SourceKey = tuple[str, str]  # (sense, topic)


class IngestError(ValueError):
    """A recording that cannot be ingested; the message names it and what to do.
    ``problem``: the same words for every recording it hits (no path, no name), by which
    ingestion lists a problem once, with how many recordings it hit; ``config``: the data
    config does not fit the bags, so the advice is to fix the config, not the bags."""

    def __init__(self, message: str, problem: str | None = None, config: bool = False) -> None:
        super().__init__(message)
        self.problem, self.config = problem, config


def _config_error(path: Path, problem: str) -> IngestError:
    return IngestError(f"{path}: {problem}", problem=problem, config=True)


def source_key(s: IngestSettings, src: Source) -> str:
    """The data config's key of a source, as its parser names it."""
    for m, sources in s.sources.items():
        for i, x in enumerate(sources):
            if x is src:
                return f"data.streams.{m}.sources[{i}]"
    return f"the source of {src.topic}"


def missing_topics_error(e: MissingTopics, path: Path, s: IngestSettings) -> IngestError:
    """A bag without topics that the data config names: the config's keys that name them,
    and the bag's topics, nearest first (the same words for every bag with those topics)."""
    problems = []
    for topic in e.missing:
        keys = [f"data.streams.{m}.topic" for m, c in s.images.items() if c.topic == topic]
        keys += [
            key
            for m, c in s.cropped.items()
            for t, key in c.box.topics(f"data.streams.{m}").items()
            if t == topic
        ]
        keys += [
            f"{source_key(s, src)}.topic"
            for sources in s.sources.values()
            for src in sources
            if src.topic == topic
        ]
        where = " and ".join(keys) or "the data config"
        near = sorted(
            e.topics, key=lambda t: -difflib.SequenceMatcher(None, topic, t).ratio()
        )  # stable: equally near ones stay in name order
        shown = ", ".join(near[:8]) + (
            ", ... (python -m fillsense.inspect BAG lists them all)" if len(near) > 8 else ""
        )
        problems.append(
            f"missing topic {topic} ({where}); the bag's {len(near)} topic(s), nearest "
            f"first: {shown or 'none'}. Fix {where} in the data config"
        )
    return _config_error(path, "; ".join(problems))


@dataclass
class SourceSamples:
    """One source's vectors as they are read, with their stamps."""

    source: Source
    t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    values: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


@dataclass
class Read:
    """What the read stage gathered: every source's samples, each camera's stamps in bag
    order and the frames of the every-n-th rule taken on the way (valid while the stamps
    never go back)."""

    samples: dict[str, list[SourceSamples]]  # vector sense -> one per source
    frame_stamps: dict[str, np.ndarray]  # image sense -> its camera's stamps
    # image sense -> bag position -> (stamp, lazy message)
    frames_on_the_way: dict[str, dict[int, tuple[int, Any]]]


@dataclass(frozen=True)
class Alignment:
    """The kept lead samples and, for each of them, the matched sample of every source:
    filtered together, so they never fall out of step."""

    lead_t: np.ndarray  # every lead sample's stamp
    lead: np.ndarray  # positions in lead_t of the kept samples
    partners: dict[SourceKey, np.ndarray]  # per source: its sample for each kept one

    def keep(self, ok: np.ndarray) -> Alignment:
        """Only the kept samples where ``ok`` (a mask or positions), partners with them."""
        return Alignment(self.lead_t, self.lead[ok], {k: v[ok] for k, v in self.partners.items()})

    def paired(self, key: SourceKey, samples: np.ndarray) -> Alignment:
        return Alignment(self.lead_t, self.lead, {**self.partners, key: samples})

    @property
    def stamps(self) -> np.ndarray:
        return self.lead_t[self.lead]


def ingest_recording(
    bag_path: Path,
    recording: str,
    held_row: dict[str, Any] | None,
    boxes: dict[str, Any] | None,
    s: IngestSettings,
) -> tuple[dict, dict]:
    """Arrays {"lead_ns", <sense>, "stamp_<sense>"} and stats; ``boxes``: each image
    sense's box source (``box_sources``)."""
    bag = Bag(bag_path)
    if s.causal:
        return _causal_recording(bag, recording, held_row, boxes, s)
    dropped: Counter = Counter()
    warnings: list[str] = []
    read = _read(bag, s, dropped)
    frames = {m: _camera_frames(bag, read, s, m, recording, warnings) for m in s.images}
    arrays = _source_arrays(read, dropped, bag_path, recording, warnings)
    windows = _held_windows(s, arrays, held_row, bag_path, recording)
    aligned = _align(s, arrays, frames, windows, dropped)
    total = len(aligned.lead_t)
    images: dict[str, list[np.ndarray]] = {}
    if s.cropped:
        try:
            track = _tracks(bag, boxes or {}, s, recording)
            images, aligned = _crops(frames, aligned, track, s, recording, dropped)
        except BOX_ERRORS as e:
            raise _box_error(bag_path, recording, e) from None
    if len(aligned.lead) == 0:
        raise IngestError(
            f"{recording}: no sample left after filtering ({total} lead samples; "
            f"dropped: {_fmt(dropped)}); check data.held thresholds, "
            "data.sync.slop_ms and the boxes (data.streams.<camera>.box)"
        )
    out = _samples(aligned, arrays, images, frames, s)
    return out, _stats(bag, recording, total, len(aligned.lead), dropped, warnings)


def _stats(bag: Bag, recording: str, lead: int, kept: int, dropped: Counter, warnings: list):
    """A recording's ingestion stats, with the bag's damage logged and listed."""
    for line in bag.damage():
        log.warning("%s: %s", recording, line)
        warnings.append(line)
    stats = {
        "lead": lead,
        "kept": kept,
        "dropped": {k: v for k, v in dropped.items() if v},
        "warnings": warnings,
    }
    if bag.truncated:
        stats["truncated"] = bag.truncated  # per file: valid prefix, lost tail
    return stats


def _causal_recording(
    bag: Bag, recording: str, held_row, boxes, s: IngestSettings
) -> tuple[dict, dict]:
    """The recording under the causal rules (``ingest/causal.py``): its messages in the bag's
    order through the engine a live stream uses."""
    from fillsense.ingest.causal import CausalError, CausalIngest

    try:
        engine = CausalIngest(s, boxes or {}, recording, held_row, live=False)
        bag.check_topics(engine.topics)
        samples = []
        for topic, t, _, msg in bag.messages(
            engine.topics, time_base=s.time_base, lazy=list(engine.cameras)
        ):
            samples += engine.push(topic, t, msg)
        samples += engine.finish()
    except CausalError as e:
        _check_sources(bag, s)
        raise IngestError(f"{bag.path}: {e}") from None
    except BOX_ERRORS as e:
        raise _box_error(bag.path, recording, e) from None
    dropped = engine.dropped
    if not samples:
        _check_sources(bag, s)
        raise IngestError(
            f"{recording}: no sample left under the causal rules (dropped: {_fmt(dropped)}); "
            "check data.held thresholds, data.sync.slop_ms and the boxes"
        )
    out: dict[str, np.ndarray] = {"lead_ns": np.array([x.lead_ns for x in samples], np.int64)}
    for m in s.modalities:
        if m not in s.stamps_only:
            out[m] = np.stack([x.values[m] for x in samples])
        out[f"stamp_{m}"] = np.array([x.stamps[m] for x in samples], np.int64)
    return out, _stats(
        bag, recording, len(engine.streams[engine.lead].t), len(samples), dropped, []
    )


def _check_sources(bag: Bag, s: IngestSettings) -> None:
    """Raise where a source of the data config does not fit the bag (a field path, a name or
    key no message holds), as the offline reader says it, the same words for every bag: the
    causal engine, message by message, sees only a drop or a failing message."""
    _read(bag, s, Counter())


def _read(bag: Bag, s: IngestSettings, dropped: Counter) -> Read:
    """One pass over the configured topics; a message that lacks a selected entry or holds a
    non-finite value is dropped and counted."""
    samples = {m: [SourceSamples(src) for src in s.sources[m]] for m in s.sources}
    by_topic: dict[str, list[SourceSamples]] = {}
    for ss in samples.values():
        for st in ss:
            by_topic.setdefault(st.source.topic, []).append(st)
    cameras: dict[str, list[str]] = {}  # camera topic -> the image senses it gives
    for m, c in s.images.items():
        cameras.setdefault(c.topic, []).append(m)
    topics = list(by_topic) + [c for c in cameras if c not in by_topic]
    # a camera's frames of the every-n-th rule are kept on the way, its other messages skipped
    # (all of them for a camera read for its stamps alone)
    keep = {
        topic: partial(_any_nth, tuple(s.images[m].every_nth for m in senses if m in s.cropped))
        for topic, senses in cameras.items()
    }
    rows = bag.rows(topics, time_base=s.time_base, keep=keep)
    read = Read(samples, {}, {})
    for topic, senses in cameras.items():
        for m in senses:
            n = s.images[m].every_nth
            read.frame_stamps[m] = rows[topic].stamps
            read.frames_on_the_way[m] = {
                pos: (int(rows[topic].stamps[pos]), msg)
                for pos, msg in rows[topic].kept.items()
                if pos % n == 0
            }
    for topic, sources in by_topic.items():
        for st in sources:
            where = source_key(s, st.source)
            st.t, st.values = _vectors(st.source, rows[topic], bag.path, dropped, where)
    return read


def _any_nth(every: tuple[int, ...], pos: int) -> bool:
    return any(pos % n == 0 for n in every)


def _vectors(
    src: Source, rows: TopicRows, path: Path, dropped: Counter, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """A source's (stamps, vectors) from its topic's messages, in the bag's order: those that
    share a layout read at once, the others one by one; as the one-by-one path drops, counts
    and refuses them. ``where``: the source's key in the data config, for the errors."""
    topic = src.topic
    found: list[tuple[np.ndarray, np.ndarray]] = []  # (positions in the topic, vectors)
    missing = 0
    try:
        for seg in rows.segments:
            many = columns_decoder(seg.decode)
            groups, one_by_one = many(seg.raws) if many else ([], range(len(seg.raws)))
            for at, cols in groups:
                try:
                    found.append((seg.first + at, src.extract(cols, len(at))))
                except MissingEntries:
                    missing += len(at)
            for i in one_by_one:
                try:
                    vec = src.extract(seg.message(i))
                except MissingEntries:
                    missing += 1
                    continue
                found.append((np.array([seg.first + i]), vec[None]))
    except FieldError as e:
        raise _config_error(
            path, f"{e}: fix the field path at {where} in the data config"
        ) from None
    if missing and not found:
        raise _no_entries(src, rows, path, where)
    if missing:
        dropped[f"missing entries ({topic})"] += missing
    finite = []
    for at, v in found:
        ok = np.isfinite(v).all(axis=1)
        if n_bad := int((~ok).sum()):
            dropped[f"non-finite values ({topic})"] += n_bad
        if ok.any():
            finite.append((at[ok], v[ok]))
    if not finite:
        return np.zeros(0, np.int64), np.zeros((0, 0))
    finite.sort(key=lambda a: int(a[0][0]))
    widths = [v.shape[1] for _, v in finite]
    if len(set(widths)) > 1:
        other = next(w for w in widths if w != widths[0])
        raise IngestError(
            f"{path}: topic {topic} gives vectors of {other} and {widths[0]} values; "
            "select fixed names/keys"
        )
    at = np.concatenate([a for a, _ in finite])
    values = np.concatenate([v for _, v in finite])
    order = np.argsort(at, kind="stable")
    return np.asarray(rows.stamps, np.int64)[at[order]], values[order]


def _no_entries(src: Source, rows: TopicRows, path: Path, where: str) -> IngestError:
    """Every message of a source lacks a selected name or key: a name that is not the
    robot's (a typo, another robot's joints), with the names its messages hold."""
    seg = next(seg for seg in rows.segments if len(seg.raws))
    present = src.entries_in(seg.message(0))
    selected, key = (src.names, "names") if src.names is not None else (src.keys, "keys")
    lacking = [n for n in selected or () if n not in present]
    if not lacking:  # every entry there, but a field with fewer values than names
        return _config_error(
            path,
            f"no message on {src.topic} has a value of each of {list(src.fields)} for each "
            f"selected name (JointState may leave velocity or effort empty): select the "
            f"fields that hold values at {where}.fields in the data config",
        )
    if all(isinstance(n, str) for n in [*lacking, *present]):
        near = "; ".join(
            f"{n!r}: nearest {difflib.get_close_matches(n, present, 3, 0.0)}" for n in lacking
        )
    else:
        near = f"they have {src.key or 'name'} {sorted(present)[:40]}"
    return _config_error(
        path,
        f"no message on {src.topic} has {src.key or 'name'}(s) {lacking} ({near}). Fix "
        f"{where}.{key} in the data config",
    )


def _camera_frames(
    bag: Bag, read: Read, s: IngestSettings, sense: str, recording: str, warnings: list[str]
) -> list[tuple[int, Any]]:
    """The used frames of one camera (``fillsense.bags.frames``), as (stamp, lazy message)
    in frame-index order; where stamps went back, the camera topic is read again for them."""
    topic = s.images[sense].topic
    picked = every_nth_frame(read.frame_stamps[sense], s.images[sense].every_nth)
    if sense in s.stamps_only:  # the same frames by the same stamps, none of them kept
        return [(int(read.frame_stamps[sense][pos]), None) for pos in picked]
    if list(picked) == list(read.frames_on_the_way[sense]):
        return list(read.frames_on_the_way[sense].values())
    msg = (
        f"{recording}: camera stamps are not monotonic; sorted by stamp and "
        "read the camera topic again"
    )
    log.warning(msg)
    warnings.append(msg)
    found = {}
    camera = bag.messages([topic], time_base=s.time_base, lazy=[topic])
    for pos, (_, t, _, m) in enumerate(camera):
        if pos in picked:
            found[pos] = (t, m)
    return [found[pos] for pos in picked]


def _source_arrays(
    read: Read, dropped: Counter, bag_path: Path, recording: str, warnings: list[str]
) -> dict[SourceKey, tuple[np.ndarray, np.ndarray]]:
    """Every source's (stamps, vectors), sorted by stamp."""
    arrays = {}
    for m, ss in read.samples.items():
        for st in ss:
            t, v = st.t, st.values
            if len(t) == 0:
                raise IngestError(
                    f"{bag_path}: no usable message on {st.source.topic} (dropped: {dict(dropped)})"
                )
            t, v = _sorted(t, v, what=st.source.topic, rec=recording, warnings=warnings)
            arrays[(m, st.source.topic)] = (t, v)
    return arrays


def _sorted(t: np.ndarray, v: np.ndarray, what: str, rec: str, warnings: list[str]):
    if len(t) > 1 and np.any(np.diff(t) < 0):
        msg = (
            f"{rec}: {what} stamps are not monotonic ({int(np.sum(np.diff(t) < 0))} steps "
            "back); sorted by stamp"
        )
        log.warning(msg)
        warnings.append(msg)
        order = np.argsort(t, kind="stable")
        return t[order], v[order]
    return t, v


def _held_windows(s: IngestSettings, arrays, held_row, bag_path, recording):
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
    topic = s.sources[h.modality][0].topic
    t, v = arrays[(h.modality, topic)]
    windows = force_windows(t, v, h)
    if not windows:
        raise _config_error(
            bag_path,
            f"the force on {topic} "
            f"never exceeds data.held.on_threshold={h.on_threshold:g} for "
            f"{h.min_duration_s:g} s: lower the threshold, or use "
            "data.held.method=manifest",
        )
    return windows


def _align(
    s: IngestSettings,
    arrays: dict[SourceKey, tuple[np.ndarray, np.ndarray]],
    frames: dict[str, list[tuple[int, Any]]],
    windows: list[tuple[int, int]],
    dropped: Counter,
) -> Alignment:
    """The lead (the used frames of the lead camera, else the lead or lowest-rate vector
    sense) inside the held windows, each paired with the nearest sample of every source and
    the nearest used frame of every other camera within the slop; a lead sample without a
    partner is dropped."""
    # the cameras' used frames (in frame-index order: sorted by stamp), as partners
    stamps = {
        (m, s.images[m].topic): (np.array([t for t, _ in frames[m]], np.int64), None)
        for m in s.images
    }
    if s.lead in s.images:
        lead_key = (s.lead, s.images[s.lead].topic)
        lead_t = stamps[lead_key][0]
    else:
        lead_mod = s.lead or min(
            s.sources, key=lambda m: len(arrays[(m, s.sources[m][0].topic)][0])
        )
        lead_key = (lead_mod, s.sources[lead_mod][0].topic)
        lead_t = arrays[lead_key][0]
    keep = inside(lead_t, windows)
    dropped["not held"] += int((~keep).sum())
    aligned = Alignment(lead_t, np.flatnonzero(keep), {})
    for key, (t, _) in {**arrays, **stamps}.items():
        if key == lead_key:
            aligned = aligned.paired(key, aligned.lead)
            continue
        j = match_nearest(aligned.stamps, t, s.slop_ms * 1e6)
        ok = j >= 0
        dropped[f"no {key[1]} within {s.slop_ms:g} ms"] += int((~ok).sum())
        aligned = aligned.keep(ok).paired(key, j[ok])
    return aligned


def _tracks(bag: Bag, boxes: dict[str, Any], s: IngestSettings, recording: str) -> Tracks:
    """Each cropped camera's box track, fed every message of the topics it reads."""
    found = tracks(boxes, s, recording, live=False)
    if found.topics:
        for topic, _, _, msg in bag.messages(sorted(found.topics), time_base=s.time_base):
            found.observe(topic, msg)
    found.finish()
    return found


def _box_error(path: Path, recording: str, e: Exception) -> IngestError:
    """A box source that does not fit the bag: the same words for every bag it hits."""
    problem = str(e).removeprefix(f"{recording}: ")
    return IngestError(f"{path}: {problem}", problem=problem, config=True)


def _crops(
    frames: dict[str, list[tuple[int, Any]]],
    aligned: Alignment,
    track: Tracks,
    s: IngestSettings,
    recording: str,
    dropped: Counter,
) -> tuple[dict[str, list[np.ndarray]], Alignment]:
    """The container crop of each aligned frame of every camera; a sample one of whose
    frames has no box or does not decode is dropped, with its partners."""
    images: dict[str, list[np.ndarray]] = {m: [] for m in s.cropped}
    good = []
    for pos in range(len(aligned.lead)):
        crops = {}
        for m, camera in s.cropped.items():
            t, lazy_msg = frames[m][aligned.partners[(m, camera.topic)][pos]]
            tr = track.by_sense.get(m)
            box = tr.box(t, causal=False) if tr else NO_BOX
            if isinstance(box, str):
                dropped[box] += 1
                break
            try:
                crops[m] = crop(tr, lazy_msg.decode(), box, s, camera.topic)
            except ImageError as e:
                dropped["undecodable image"] += 1
                log.warning("%s: frame %d dropped: %s", recording, t, e)
                break
        else:
            for m, c in crops.items():
                images[m].append(c)
            good.append(pos)
    return images, aligned.keep(np.asarray(good, np.int64))


def _samples(
    aligned: Alignment,
    arrays: dict[SourceKey, tuple[np.ndarray, np.ndarray]],
    images: dict[str, list[np.ndarray]],
    frames: dict[str, list[tuple[int, Any]]],
    s: IngestSettings,
) -> dict[str, np.ndarray]:
    """The recording's samples: each camera's crops (none of a camera read for its stamps
    alone), each vector sense's vectors (its sources concatenated, averaged over the window
    where one is set), and their stamps."""
    lead_ns = aligned.stamps
    out: dict[str, np.ndarray] = {"lead_ns": lead_ns}
    for m, camera in s.images.items():
        if m in images:
            out[m] = np.stack(images[m]).astype(np.uint8)
        used = aligned.partners[(m, camera.topic)]
        out[f"stamp_{m}"] = np.array([frames[m][j][0] for j in used], np.int64)
    for m, sources in s.sources.items():
        parts = []
        for k, src in enumerate(sources):
            t, v = arrays[(m, src.topic)]
            j = aligned.partners[(m, src.topic)]
            parts.append(window_mean(v, t, t[j], s.window_ms * 1e6) if s.window_ms > 0 else v[j])
            if k == 0:
                out[f"stamp_{m}"] = t[j]
        out[m] = np.concatenate(parts, axis=1).astype(np.float32)
    return out


def _fmt(dropped: Counter) -> str:
    return ", ".join(f"{k} {v}" for k, v in dropped.items() if v) or "nothing"

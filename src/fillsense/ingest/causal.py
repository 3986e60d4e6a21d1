"""The causal ingestion rules (``data.causal: true``): what a live robot can apply one message
at a time. ``CausalIngest`` is fed messages in arrival order and gives each sample as soon as
nothing that arrives later could change it. Ingesting a recording under these rules feeds it
the bag's messages (``ingest_recording``), and ``fillsense.stream`` feeds it live ones: one
implementation, so the two give the same samples.

Against the offline rules (``held.py``, ``sync.py``, ``Boxes.lookup``), which may look ahead:

- held phase (``held.method: force``): each channel's zero is the median of the first
  ``baseline_s`` alone (no drift line to the last one), the moving mean trails (the last
  ``smooth_s`` of samples, their count from the baseline's median period), and a contact
  counts once it has lasted ``min_duration_s`` (rather than a contact being dropped whole when
  shorter). A lead sample is held when the force sample at or before it is a counted contact
  and the one at or after it is still in contact;
- synchronisation: lead samples take, in time order, the nearest partner within ``slop_ms``
  that no earlier sample took (ties to the earlier partner), decided once every partner
  stream has passed the lead's stamp + slop;
- boxes (``box_sources``): a frame's own annotated box, never one interpolated towards a
  later annotation; tf from the transforms stamped at most ``slop_ms`` after the frame,
  decided once the tf has passed that stamp.

A topic's stamps must not go back: a message whose stamp is before its topic's last is
dropped and counted.

A live stream also has a silence rule (``Silence``; ingestion has none, so the caches are
what they were): a topic that gives nothing for longer than the timeout, by the stamps of the
messages fed (never by the wall clock, so a replay gives what the robot did), no longer holds
up the samples that wait for it. Each is decided with what that topic gave before its
silence: without its sense where ``Silence.may_miss`` allows it (the strategy treats a
missing sense as in robustness), else dropped and counted; a silent force sense leaves the
held phase as its last sample had it. Each silence is logged and counted."""

from __future__ import annotations

import logging
from bisect import bisect_left, bisect_right
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import median
from typing import Any

import numpy as np

from fillsense.bags.reader import LazyMessage
from fillsense.ingest.box_sources import crop, tracks
from fillsense.ingest.config import IngestSettings
from fillsense.ingest.data_config import HeldConfig
from fillsense.ingest.fields import FieldError, MissingEntries, Source
from fillsense.ingest.images import ImageError

log = logging.getLogger(__name__)


class CausalError(ValueError):
    """Settings the causal rules cannot follow; says what to set."""


class HeldTracker:
    """The held phase from a force stream, one sample at a time (the module's rule)."""

    def __init__(self, h: HeldConfig) -> None:
        self.h = h
        self.t: list[int] = []  # the processed samples' stamps, with their state:
        self.on: list[bool] = []  # in contact
        self.counted: list[bool] = []  # in a contact that has lasted min_duration_s
        self._baseline: list[tuple[int, np.ndarray]] = []
        self._zero: np.ndarray | None = None
        self._k = 1
        self._recent: deque = deque()
        self._contact = False
        self._since = 0

    def push(self, t: int, v: np.ndarray) -> None:
        if self._zero is None:
            first = self._baseline[0][0] if self._baseline else t
            if t - first < self.h.baseline_s * 1e9:
                self._baseline.append((t, v))
                return
            self._settle()
        self._process(t, v)

    def finish(self) -> None:
        if self._zero is None and self._baseline:
            self._settle()

    def _settle(self) -> None:
        stamps = np.array([t for t, _ in self._baseline], np.int64)
        self._zero = np.median(np.stack([v for _, v in self._baseline]), axis=0)
        if len(stamps) > 1 and self.h.smooth_s > 0:
            period = float(np.median(np.diff(stamps))) / 1e9
            self._k = max(1, int(round(self.h.smooth_s / max(period, 1e-9))))
        pending, self._baseline = self._baseline, []
        for t, v in pending:
            self._process(t, v)

    def _process(self, t: int, v: np.ndarray) -> None:
        self._recent.append(v - self._zero)
        if len(self._recent) > self._k:
            self._recent.popleft()
        magnitude = float(np.linalg.norm(np.mean(np.stack(self._recent), axis=0)))
        if not self._contact and magnitude > self.h.on_threshold:
            self._contact, self._since = True, t
        elif self._contact and magnitude < self.h.off_threshold:
            self._contact = False
        self.t.append(t)
        self.on.append(self._contact)
        self.counted.append(self._contact and t - self._since >= self.h.min_duration_s * 1e9)

    def decided(self, stamp: int) -> bool:
        """Whether ``held(stamp)`` can no longer change (a processed sample at or after it)."""
        return bool(self.t) and self.t[-1] >= stamp

    def held(self, stamp: int) -> bool:
        before = bisect_right(self.t, stamp) - 1
        after = bisect_left(self.t, stamp)
        if before < 0 or after >= len(self.t):
            return False
        return self.counted[before] and self.on[after]


@dataclass
class _Partner:
    """One partner stream's samples so far (a vector source's, or a camera's used frames)."""

    t: list[int] = field(default_factory=list)
    items: list[Any] = field(default_factory=list)
    used: set = field(default_factory=set)
    done: bool = False

    def passed(self, stamp: int, slop: float) -> bool:
        return self.done or (bool(self.t) and self.t[-1] > stamp + slop)

    def nearest_free(self, stamp: int, slop: float) -> int | None:
        best, gap = None, None
        for j in range(bisect_left(self.t, stamp - slop), bisect_right(self.t, stamp + slop)):
            d = abs(self.t[j] - stamp)
            if j not in self.used and (gap is None or d < gap):
                best, gap = j, d
        return best


@dataclass
class Sample:
    """One synchronised sample: each sense's cache value, and each sense's stamp; ``missing``:
    the senses a silent topic left out (``Silence``), with no value and no stamp."""

    lead_ns: int
    values: dict[str, np.ndarray]
    stamps: dict[str, int]
    missing: frozenset[str] = frozenset()


def _never(missing: frozenset[str]) -> bool:
    return False


@dataclass(frozen=True)
class Silence:
    """When a topic is silent: nothing from it for ``seconds``, or (None) for ``periods``
    times the lead's sample period (the median gap of its first samples; no timeout before
    it has two). ``may_miss(senses)``: whether a sample may go without those senses."""

    seconds: float | None = None
    periods: float = 3.0
    may_miss: Callable[[frozenset[str]], bool] = _never


def read_topics(s: IngestSettings) -> list[str]:
    """The topics ingestion of ``s`` reads: each vector source's, then each camera's."""
    sources = [src.topic for srcs in s.sources.values() for src in srcs]
    cameras = [c.topic for c in s.images.values()]
    return list(dict.fromkeys(sources + cameras))


class CausalIngest:
    """``push(topic, stamp, message)`` -> the samples that message completes; ``finish()``
    at the end of a recording -> the rest. ``dropped``: counts by reason, as ingestion's.
    ``boxes``: each cropped image sense's box source (``box_sources``; none for a camera
    of ``IngestSettings.stamps_only``); ``held_row``:
    the manifest row where ``held.method`` is manifest. ``silences``: each topic's silences
    (``Silence``), ``silent``: those silent now, ``missing``: samples given without a sense."""

    def __init__(
        self,
        s: IngestSettings,
        boxes: dict[str, Any],
        recording: str,
        held_row: dict[str, Any] | None = None,
        live: bool = True,
        silence: Silence | None = None,
    ) -> None:
        """``live``: decide each sample as soon as it can be decided (a stream); False: only
        at ``finish``, with the whole recording known (ingestion, which shows that deciding
        early changed nothing). ``silence``: the live stream's rule for a silent topic."""
        if not s.lead:
            raise CausalError(
                "the causal rules need a lead sense (data.sync.lead, or a camera): the "
                "lowest-rate one is known only at a recording's end"
            )
        if s.window_ms > 0:
            raise CausalError("the causal rules need data.sync.window_ms=0")
        self.s, self.boxes, self.recording, self.live = s, boxes, recording, live
        self.slop = s.slop_ms * 1e6
        self.dropped: Counter = Counter()
        self.sources: dict[str, list[tuple[str, int, Source]]] = {}  # topic -> (sense, k, src)
        for m, srcs in s.sources.items():
            for k, src in enumerate(srcs):
                self.sources.setdefault(src.topic, []).append((m, k, src))
        self.cameras: dict[str, list[str]] = {}  # topic -> its image senses
        for m, c in s.images.items():
            self.cameras.setdefault(c.topic, []).append(m)
        self.topics = read_topics(s)
        # the silence rule watches the senses' topics, not a box source's own (a latched
        # /tf_static is sent once)
        self._watched = list(self.topics)
        self.tracks = tracks(boxes, s, recording, live)  # the boxes' own topics (tf, ...)
        self.topics += sorted(self.tracks.topics - set(self.topics))
        self.silence = silence
        self.silences: Counter = Counter()  # topic -> times it went silent
        self.missing: Counter = Counter()  # sense -> samples given without it
        self.silent: set[str] = set()
        self._now: int | None = None  # the latest stamp fed, of any topic
        self._start = 0
        self._timeout_ns: tuple[int, float | None] = (0, None)  # (lead samples, timeout)
        self._frames = {m: 0 for m in s.images}  # camera messages seen, per image sense
        self._last: dict[str, int] = {}
        # every stream a sample draws on: ("image", sense) or (sense, source index)
        self.streams: dict[tuple, _Partner] = {("image", m): _Partner() for m in s.images}
        for m, srcs in s.sources.items():
            for k in range(len(srcs)):
                self.streams[(m, k)] = _Partner()
        self.lead = ("image", s.lead) if s.lead in s.images else (s.lead, 0)
        self._leads: deque = deque()  # lead stream positions not yet decided
        self.tracker: HeldTracker | None = None
        self._window: tuple[int, int] | None = None
        h = s.held
        if h.method == "force":
            self.tracker = HeldTracker(h)
            self._force = (h.modality, 0)
        elif h.method == "manifest":
            try:
                self._window = (int(held_row["held_start_ns"]), int(held_row["held_end_ns"]))
            except (KeyError, TypeError, ValueError):
                raise CausalError(
                    f"{recording}: data.held.method=manifest needs held_start_ns and "
                    "held_end_ns in its manifest.csv row"
                ) from None

    # ------------------------------------------------------------------ input

    def push(self, topic: str, stamp: int, msg: Any) -> list[Sample]:
        stamp = int(stamp)
        if topic in self.tracks.topics:  # timed by their own stamps (a transform's, ...)
            self.tracks.observe(topic, msg)
            return self._decide() if self.live else []
        if stamp < self._last.get(topic, stamp):
            self.dropped[f"stamp went back ({topic})"] += 1
            return []
        self._last[topic] = stamp
        if self.silence is not None:
            self._clock(topic, stamp)
        for m in self.cameras.get(topic, ()):
            n = self._frames[m]
            self._frames[m] += 1
            if n % self.s.images[m].every_nth == 0:
                # a camera read for its stamps alone keeps no frame
                self._append(("image", m), stamp, None if m in self.s.stamps_only else msg)
        for m, k, src in self.sources.get(topic, ()):
            try:
                vec = src.extract(msg)
            except MissingEntries:
                self.dropped[f"missing entries ({topic})"] += 1
                continue
            except FieldError as e:
                raise CausalError(f"{self.recording}: {e} (fix the field path)") from None
            if not np.isfinite(vec).all():
                self.dropped[f"non-finite values ({topic})"] += 1
                continue
            self._append((m, k), stamp, vec)
            if self.tracker is not None and (m, k) == self._force:
                self.tracker.push(stamp, vec)
        return self._decide() if self.live else []

    def finish(self) -> list[Sample]:
        for p in self.streams.values():
            p.done = True
        if self.tracker is not None:
            self.tracker.finish()
        self.tracks.finish()
        out = self._decide(final=True)
        self.tracks.check()
        return out

    def _timeout(self) -> float | None:
        """In ns; None: not known yet. Worked out again only when the lead has a new sample
        (each message pays for this)."""
        if self.silence.seconds is not None:
            return self.silence.seconds * 1e9
        t = self.streams[self.lead].t
        n = min(len(t), 11)  # the period of the first ten gaps: fixed from there on
        if n != self._timeout_ns[0]:
            gaps = [b - a for a, b in zip(t[: n - 1], t[1:n], strict=True)]
            self._timeout_ns = (n, self.silence.periods * median(gaps) if gaps else None)
        return self._timeout_ns[1]

    def _clock(self, topic: str, stamp: int) -> None:
        """Time moves on to ``stamp``: which topics are silent now."""
        if self._now is None:
            self._now = self._start = stamp
        self._now = max(self._now, stamp)
        if topic in self.silent:
            self.silent.discard(topic)
            log.info("%s: %s is back", self.recording, topic)
        if (timeout := self._timeout()) is None:
            return
        for t in self._watched:
            gap = self._now - self._last.get(t, self._start)
            if gap > timeout and t not in self.silent:
                self.silent.add(t)
                self.silences[t] += 1
                log.warning(
                    "%s: %s silent for %.2f s (timeout %.2f s): the samples that wait for it "
                    "go without it where the model allows, else are dropped",
                    self.recording, t, gap / 1e9, timeout / 1e9,
                )  # fmt: skip

    def _append(self, key: tuple, stamp: int, item: Any) -> None:
        p = self.streams[key]
        p.t.append(stamp)
        p.items.append(item)
        if key == self.lead:
            self._leads.append(len(p.t) - 1)

    # ------------------------------------------------------------------ decisions

    def _held(self, stamp: int, final: bool) -> bool | None:
        """Whether the lead sample at ``stamp`` is held; None: not known yet."""
        if self.tracker is not None:
            if final or self.tracker.decided(stamp):
                return self.tracker.held(stamp)
            if self._topic(self._force) not in self.silent:
                return None
            return bool(self.tracker.counted and self.tracker.counted[-1])  # as it last was
        if self._window is not None:
            return self._window[0] <= stamp <= self._window[1]
        return True

    def _decide(self, final: bool = False) -> list[Sample]:
        out = []
        lead = self.streams[self.lead]
        partners = {k: p for k, p in self.streams.items() if k != self.lead}
        while self._leads:
            i = self._leads[0]
            stamp = lead.t[i]
            held = self._held(stamp, final)
            waiting = {k for k, p in partners.items() if not p.passed(stamp, self.slop)}
            if held is None or any(self._topic(k) not in self.silent for k in waiting):
                break
            if not self.tracks.ready(stamp + self.slop):  # a partner frame's box may change
                break
            self._leads.popleft()
            if not held:
                self.dropped["not held"] += 1
                continue
            chosen = {k: p.nearest_free(stamp, self.slop) for k, p in partners.items()}
            lost = {k for k, j in chosen.items() if j is None}
            if gone := [k for k in chosen if k in lost and k not in waiting]:
                self.dropped[f"no {self._topic(gone[0])} within {self.s.slop_ms:g} ms"] += 1
                continue
            senses = frozenset(k[1] if k[0] == "image" else k[0] for k in lost)
            if lost and not self.silence.may_miss(senses):
                silent = next(k for k in chosen if k in lost)
                self.dropped[f"{self._topic(silent)} silent"] += 1
                continue
            for k, j in chosen.items():
                if j is not None:
                    partners[k].used.add(j)
            chosen[self.lead] = i
            sample = self._sample(stamp, chosen, senses)
            if sample is not None:
                out.append(sample)
        return out

    def _topic(self, key: tuple) -> str:
        m, k = key
        return self.s.images[k].topic if m == "image" else self.s.sources[m][k].topic

    def _sample(
        self, stamp: int, chosen: dict[tuple, int | None], missing: frozenset[str]
    ) -> Sample | None:
        values, stamps = {}, {}
        for m in self.s.images:
            if m in missing:
                continue
            p = self.streams[("image", m)]
            t, msg = p.t[chosen[("image", m)]], p.items[chosen[("image", m)]]
            stamps[m] = t
            if m in self.s.stamps_only:
                continue
            track = self.tracks.by_sense.get(m)
            box = track.box(t, causal=True) if track else "no box"
            if isinstance(box, str):
                self.dropped[box] += 1
                return None
            try:
                msg = msg.decode() if isinstance(msg, LazyMessage) else msg
                values[m] = crop(track, msg, box, self.s, self.s.images[m].topic)
            except ImageError:
                self.dropped["undecodable image"] += 1
                return None
        for m, srcs in self.s.sources.items():
            if m in missing:
                continue
            parts = []
            for k in range(len(srcs)):
                p = self.streams[(m, k)]
                j = chosen[(m, k)]
                parts.append(p.items[j])
                if k == 0:
                    stamps[m] = p.t[j]
            values[m] = np.concatenate(parts).astype(np.float32)
        self.missing.update(missing)
        return Sample(stamp, values, stamps, missing)

"""The ingestion settings of a data config, validated once, with errors that name the key."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fillsense.ingest.fields import FieldError, Source, sources_from_config

MODALITIES = ("vision", "tactile", "proprio")
HELD_METHODS = ("force", "manifest", "none")
ON_BAD_RECORDING = ("fail", "skip")


class DataConfigError(ValueError):
    """A data config that cannot work; the message names the key and what to do."""


@dataclass(frozen=True)
class HeldSettings:
    method: str
    modality: str
    baseline_s: float
    on_threshold: float
    off_threshold: float
    min_duration_s: float
    smooth_s: float


@dataclass(frozen=True)
class IngestSettings:
    dataset_dir: Path
    cache_dir: Path
    modalities: tuple[str, ...]
    class_names: tuple[str, ...]
    vision_topic: str | None
    every_nth: int
    sources: dict[str, tuple[Source, ...]]  # non-visual modality -> its sources
    time_base: str
    held: HeldSettings
    lead: str
    slop_ms: float
    window_ms: float
    image_size: int
    margin: float
    invert: bool
    box_tolerance_ms: float
    workers: int
    on_bad_recording: str = "fail"  # fail | skip; the cache key names what was skipped

    def fingerprint(self) -> dict[str, Any]:
        """Everything that changes what ingestion produces (not where, not how fast)."""
        d = asdict(self)
        for k in ("dataset_dir", "cache_dir", "workers", "on_bad_recording"):
            d.pop(k)
        return d


def _number(cfg: dict, key: str, where: str, minimum: float = 0.0) -> float:
    value = cfg.get(key)
    if not isinstance(value, int | float) or isinstance(value, bool) or value < minimum:
        raise DataConfigError(f"{where}.{key} must be a number >= {minimum}, got {value!r}")
    return float(value)


def ingest_settings(data: dict) -> IngestSettings:
    """``data`` is the composed ``data`` config as a plain dict."""
    mods = tuple(data.get("modalities") or ())
    if not mods or any(m not in MODALITIES for m in mods) or len(set(mods)) != len(mods):
        raise DataConfigError(
            f"data.modalities must be a non-empty subset of {MODALITIES}, got {list(mods)}"
        )
    streams = data.get("streams") or {}
    for m in mods:
        if m not in streams:
            raise DataConfigError(
                f"data.modalities has {m!r} but data.streams.{m} is not "
                "configured: add its topic and fields"
            )
    classes = tuple(data.get("class_names") or ())
    if len(classes) < 2 or len(set(classes)) != len(classes):
        raise DataConfigError(
            f"data.class_names must list at least 2 distinct classes, got {list(classes)}"
        )
    vision_topic, every_nth = None, 1
    if "vision" in mods:
        v = streams["vision"]
        vision_topic = v.get("topic")
        if not vision_topic:
            raise DataConfigError("data.streams.vision.topic is missing")
        every_nth = v.get("every_nth", 1)
        if not isinstance(every_nth, int) or every_nth < 1:
            raise DataConfigError(
                f"data.streams.vision.every_nth must be an integer >= 1, got {every_nth!r}"
            )
    try:
        sources = {m: tuple(sources_from_config(m, streams[m])) for m in mods if m != "vision"}
    except FieldError as e:
        raise DataConfigError(str(e)) from None

    h = dict(data.get("held") or {})
    method = h.get("method", "none")
    if method not in HELD_METHODS:
        raise DataConfigError(f"data.held.method must be one of {HELD_METHODS}, got {method!r}")
    held_mod = h.get("modality", "tactile")
    if method == "force":
        if held_mod not in sources:
            raise DataConfigError(
                f"data.held.method=force reads data.held.modality={held_mod!r}, which is not "
                f"a selected non-visual modality ({sorted(sources)}); select it, or use "
                "data.held.method=manifest"
            )
        if h.get("off_threshold", 0) > h.get("on_threshold", 0):
            raise DataConfigError("data.held.off_threshold must not exceed on_threshold")
    held = HeldSettings(
        method=method,
        modality=held_mod,
        baseline_s=_number(h, "baseline_s", "data.held") if method == "force" else 0.0,
        on_threshold=_number(h, "on_threshold", "data.held") if method == "force" else 0.0,
        off_threshold=_number(h, "off_threshold", "data.held") if method == "force" else 0.0,
        min_duration_s=_number(h, "min_duration_s", "data.held") if method == "force" else 0.0,
        smooth_s=float(h.get("smooth_s", 0.0)) if method == "force" else 0.0,
    )
    time_base = data.get("time_base", "header")
    if time_base not in ("header", "log"):
        raise DataConfigError(f"data.time_base must be header or log, got {time_base!r}")

    sync = dict(data.get("sync") or {})
    lead = sync.get("lead") or None
    if lead is not None and lead not in mods:
        raise DataConfigError(
            f"data.sync.lead={lead!r} is not a selected modality "
            f"{list(mods)}; set it to one of them or null"
        )
    if lead is None:
        lead = "vision" if "vision" in mods else ""  # resolved per recording by rate
    pre = dict(data.get("preprocess") or {})
    size = pre.get("image_size", 64)
    if "vision" in mods and (not isinstance(size, int) or size < 8):
        raise DataConfigError(f"data.preprocess.image_size must be an integer >= 8, got {size!r}")
    workers = data.get("ingest_workers", 1)
    if not isinstance(workers, int) or workers < 1:
        raise DataConfigError(f"data.ingest_workers must be an integer >= 1, got {workers!r}")
    on_bad = data.get("on_bad_recording", "fail")
    if on_bad not in ON_BAD_RECORDING:
        raise DataConfigError(
            f"data.on_bad_recording must be one of {list(ON_BAD_RECORDING)}, got {on_bad!r}"
        )
    return IngestSettings(
        dataset_dir=Path(str(data.get("dataset_dir"))).expanduser(),
        cache_dir=Path(str(data.get("cache_dir", "data/cache"))).expanduser(),
        modalities=tuple(m for m in MODALITIES if m in mods),
        class_names=classes,
        vision_topic=vision_topic,
        every_nth=every_nth,
        sources=sources,
        time_base=time_base,
        held=held,
        lead=lead,
        slop_ms=_number(sync, "slop_ms", "data.sync"),
        window_ms=_number(sync, "window_ms", "data.sync") if "window_ms" in sync else 0.0,
        image_size=int(size),
        margin=float(pre.get("margin", 0.15)),
        invert=bool(pre.get("invert", True)),
        box_tolerance_ms=float(pre.get("box_tolerance_ms", 400.0)),
        workers=workers,
        on_bad_recording=on_bad,
    )

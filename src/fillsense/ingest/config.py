"""What ingestion does with a data config: the settings resolved (the lead sense picked, the
held-phase thresholds that do not apply zeroed), and their fingerprint, which keys the cache."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from fillsense.ingest.data_config import DataConfig, HeldConfig, VectorStream
from fillsense.ingest.fields import Source


@dataclass(frozen=True)
class IngestSettings:
    dataset_dir: Path
    cache_dir: Path
    modalities: tuple[str, ...]
    class_names: tuple[str, ...]
    vision_topic: str | None
    every_nth: int
    sources: dict[str, tuple[Source, ...]]  # selected non-visual modality -> its sources
    time_base: str
    held: HeldConfig
    lead: str  # "": the lowest-rate selected sense, resolved per recording
    slop_ms: float
    window_ms: float
    image_size: int
    margin: float
    invert: bool
    box_tolerance_ms: float
    workers: int
    on_bad_recording: str  # fail | skip; the cache key names what was skipped

    def fingerprint(self) -> dict[str, Any]:
        """Everything that changes what ingestion produces (not where, not how fast)."""
        d = asdict(self)
        for k in ("dataset_dir", "cache_dir", "workers", "on_bad_recording"):
            d.pop(k)
        return d


def ingest_settings(cfg: DataConfig) -> IngestSettings:
    """The ingestion settings of a parsed data config."""
    vision, pre = cfg.vision, cfg.preprocess
    held = cfg.held
    if held.method != "force":  # thresholds that do not apply stay out of the cache key
        held = replace(
            held,
            baseline_s=0.0,
            on_threshold=0.0,
            off_threshold=0.0,
            min_duration_s=0.0,
            smooth_s=0.0,
        )
    lead = cfg.sync.lead or ("vision" if vision else "")
    return IngestSettings(
        dataset_dir=cfg.dataset_dir,
        cache_dir=cfg.cache_dir,
        modalities=cfg.modalities,
        class_names=cfg.class_names,
        vision_topic=vision.topic if vision else None,
        every_nth=vision.every_nth if vision else 1,
        sources={
            m: s.sources for m in cfg.modalities if isinstance(s := cfg.streams[m], VectorStream)
        },
        time_base=cfg.time_base,
        held=held,
        lead=lead,
        slop_ms=cfg.sync.slop_ms,
        window_ms=cfg.sync.window_ms,
        image_size=pre.image_size,
        margin=pre.margin,
        invert=pre.invert,
        box_tolerance_ms=pre.box_tolerance_ms,
        workers=cfg.ingest_workers,
        on_bad_recording=cfg.on_bad_recording,
    )

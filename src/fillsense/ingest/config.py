"""What ingestion does with a data config: the settings resolved (the lead sense picked, the
held-phase thresholds that do not apply zeroed), and their fingerprint, which keys the cache."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

from fillsense.formats.inert_keys import INGEST_ONLY_KEYS
from fillsense.ingest.box_config import DEFAULT_TOLERANCE_MS, AnnotationsBox
from fillsense.ingest.data_config import (
    DataConfig,
    DataConfigError,
    HeldConfig,
    ImageStream,
    VectorStream,
)
from fillsense.ingest.fields import Source


@dataclass(frozen=True)
class IngestSettings:
    dataset_dir: Path
    cache_dir: Path
    modalities: tuple[str, ...]
    class_names: tuple[str, ...]
    images: dict[str, ImageStream]  # selected image sense -> its camera
    sources: dict[str, tuple[Source, ...]]  # selected vector sense -> its sources
    time_base: str
    held: HeldConfig
    lead: str  # a selected sense; "": the lowest-rate vector sense, resolved per recording
    slop_ms: float
    window_ms: float
    image_size: int
    margin: float
    invert: bool
    workers: int
    on_bad_recording: str  # fail | skip; the cache key names what was skipped
    causal: bool = False  # the live rules (ingest/causal.py), not the offline ones
    # image senses whose camera is read for its stamps alone: it still leads or partners the
    # synchronisation, so the samples are those of the cache, but no frame of it is decoded
    # or cropped and it needs no box; the samples hold only its stamps. What a model that does
    # not read the camera needs (deploy/inputs.py); never a cache's (it holds every sense)
    stamps_only: tuple[str, ...] = ()

    def fingerprint(self) -> dict[str, Any]:
        """Everything that changes what ingestion produces (not where, not how fast: the
        settings of ``formats.inert_keys.INGEST_ONLY_KEYS`` are left out)."""
        d = asdict(self)
        for k in INGEST_ONLY_KEYS:
            d.pop(k)
        if not d["causal"]:  # the offline rules keep the cache keys they had before it
            d.pop("causal")
        if not d["stamps_only"]:  # every cache's: every camera cropped
            d.pop("stamps_only")
        d["images"] = {m: self._camera_key(m) for m in self.images}
        d["box_tolerance_ms"] = self._tolerance_key()
        return d

    # What every cache key held before the box sources (data.preprocess.box_tolerance_ms, the
    # shipped value), there with or without a camera: the keys of annotated caches, and of
    # caches with no camera, stay what they were.
    TOLERANCE_KEY_MS: ClassVar[float] = DEFAULT_TOLERANCE_MS

    def _tolerance_key(self) -> float:
        """The annotated cameras' tolerance (the first's), where the key has always held it."""
        annotated = [c.box.settings for c in self.images.values() if c.box.source == "annotations"]
        return annotated[0].tolerance_ms if annotated else self.TOLERANCE_KEY_MS

    def _camera_key(self, m: str) -> dict[str, Any]:
        c = self.images[m]
        key: dict[str, Any] = {"topic": c.topic, "every_nth": c.every_nth}
        box = c.box.settings
        if not isinstance(box, AnnotationsBox):  # the source and its settings
            key["box"] = c.box.fingerprint()
        elif box.tolerance_ms != self._tolerance_key():  # a second camera's own tolerance
            key["box_tolerance_ms"] = box.tolerance_ms
        # which COCO file holds the boxes changes nothing: their content keys each shard
        return key

    def sense_type(self, sense: str) -> str:
        return "image" if sense in self.images else "vector"

    @property
    def cropped(self) -> dict[str, ImageStream]:
        """The image senses whose frames are decoded and cropped (each needs a box)."""
        return {m: c for m, c in self.images.items() if m not in self.stamps_only}


def ingest_settings(cfg: DataConfig) -> IngestSettings:
    """The ingestion settings of a parsed data config."""
    pre = cfg.preprocess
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
    if cfg.causal and cfg.sync.window_ms > 0:
        raise DataConfigError(
            f"data.causal=true needs data.sync.window_ms=0 (got {cfg.sync.window_ms:g}): a "
            "partner averaged over +- a window reads messages after the sample"
        )
    images = {m: cfg.streams[m] for m in cfg.images}
    for m, camera in images.items():
        if camera.box.source in ("tf", "detections") and cfg.time_base != "header":
            raise DataConfigError(
                f"data.streams.{m}.box.source={camera.box.source} looks the box up by the "
                "frames' header stamps, as tf and a detector stamp theirs: it needs "
                f"data.time_base=header (got {cfg.time_base})"
            )
    lead = cfg.sync.lead or next(iter(images), "")  # the (first) camera leads by default
    return IngestSettings(
        dataset_dir=cfg.dataset_dir,
        cache_dir=cfg.cache_dir,
        modalities=cfg.modalities,
        class_names=cfg.class_names,
        images=images,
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
        workers=cfg.ingest_workers,
        on_bad_recording=cfg.on_bad_recording,
        causal=cfg.causal,
    )

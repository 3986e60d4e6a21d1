"""The data config (``conf/data/<robot>.yaml``), parsed once into frozen dataclasses.

The YAML is the only place that gives a key its value: every key is required and an unknown
one is an error, so a config that leaves a key out (or misspells it) fails naming it instead
of silently getting another pipeline. Ingestion, the DataModule, inspect, export_frames and
predict all read this object; ``parse_data_config`` is the one way to get it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import MISSING, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from fillsense.formats.legacy_keys import renamed_in
from fillsense.ingest.fields import FieldError, Source, sources_from_config

if TYPE_CHECKING:
    from fillsense.ingest.box_config import BoxConfig

log = logging.getLogger(__name__)

HELD_METHODS = ("force", "manifest", "none")
TIME_BASES = ("header", "log")
ON_BAD_RECORDING = ("fail", "skip")
# Hydra's key: it names what the config builds (the DataModule), no setting of the data.
HYDRA_TARGET = "_target_"


class DataConfigError(ValueError):
    """A data config that cannot work; the message names the key and what to do."""


@dataclass(frozen=True)
class ImageStream:
    """A camera topic (CompressedImage or Image): every n-th frame by header stamp, cropped
    around the container's box (``box``: where each frame's comes from, ``box_config``) and
    resized."""

    sense_type: ClassVar[str] = "image"
    topic: str
    every_nth: int
    box: BoxConfig


@dataclass(frozen=True)
class VectorStream:
    """Numbers from one or more topics, concatenated in the order of ``sources``."""

    sense_type: ClassVar[str] = "vector"
    sources: tuple[Source, ...]


# A sense's ``type`` in the data config: what it is read as, and which net it gets (a CNN for
# an image, an MLP for a vector: conf/unimodal/).
SENSE_TYPES = {"image": ImageStream, "vector": VectorStream}
# A sense's name becomes a file name, a batch key and a config key (unimodal.<sense>): a
# lowercase identifier, none of the batch's other keys nor of conf/unimodal/'s own.
SENSE_NAME = re.compile(r"[a-z][a-z0-9_]*")
RESERVED_NAMES = ("label", "index", "features", "lead_ns", "name", "fallback", *SENSE_TYPES)


@dataclass(frozen=True)
class Topic:
    """One topic the config reads, named for reports: the camera (``source`` None) or one
    source of a vector sense (``tactile[1]`` where a sense has several)."""

    name: str
    topic: str
    source: Source | None


@dataclass(frozen=True)
class HeldConfig:
    method: str
    modality: str
    baseline_s: float
    on_threshold: float
    off_threshold: float
    min_duration_s: float
    smooth_s: float


@dataclass(frozen=True)
class SyncConfig:
    lead: str | None
    slop_ms: float
    window_ms: float


@dataclass(frozen=True)
class PreprocessConfig:
    image_size: int
    margin: float
    invert: bool


@dataclass(frozen=True)
class SplitConfig:
    method: str
    val_fraction: float
    group: str | None  # method=group: the manifest column whose values are held out whole
    folds: int | None  # k-fold cross-validation: k (val_fraction unused), or None
    fold: int  # which of the k folds is the validation split
    # the seed that deals the k folds: fixed, so that fold i holds out the same units for
    # every run seed (the run seed deals the held-out fraction without folds)
    fold_seed: int = 0


@dataclass(frozen=True)
class DataConfig:
    dataset_dir: Path
    cache_dir: Path
    modalities: tuple[str, ...]  # the selected senses, in the order of streams
    class_names: tuple[str, ...]
    streams: dict[str, ImageStream | VectorStream]  # every configured sense, config order
    time_base: str
    held: HeldConfig
    sync: SyncConfig
    preprocess: PreprocessConfig
    split: SplitConfig
    seed: int
    ingest_workers: int
    on_bad_recording: str
    batch_size: int
    num_workers: int
    pin_memory: bool
    device_cache: str  # auto | on | off (data/device_cache.py)
    device_cache_fraction: float
    device_cache_accelerator: str
    # the rules a live robot can apply one message at a time (fillsense.stream); the
    # default, the offline rules, may look ahead in the recording (ingest/causal.py)
    causal: bool = False

    def sense_type(self, sense: str) -> str:
        """The sense's type: ``image`` or ``vector`` (``SENSE_TYPES``)."""
        return self.streams[sense].sense_type

    @property
    def images(self) -> tuple[str, ...]:
        """The selected image senses (cameras), in the order of ``modalities``."""
        return tuple(m for m in self.modalities if self.sense_type(m) == "image")

    def topics(self) -> list[Topic]:
        """Every topic of every configured stream, in config order (what inspect checks)."""
        out = []
        for name, stream in self.streams.items():
            if isinstance(stream, ImageStream):
                out.append(Topic(name, stream.topic, None))
                continue
            many = len(stream.sources) > 1
            for i, src in enumerate(stream.sources):
                out.append(Topic(f"{name}[{i}]" if many else name, src.topic, src))
        return out


def _section(cfg: Any, where: str, cls) -> dict[str, Any]:
    """``cfg`` as a dict with exactly the keys of ``cls``: a missing or unknown key is an
    error naming it."""
    if not isinstance(cfg, dict):
        raise DataConfigError(f"{where} must be a mapping, got {cfg!r}")
    names = [f.name for f in fields(cls)]
    if unknown := sorted(set(cfg) - set(names)):
        raise DataConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(names)}")
    # a key added later has a default: the config of a run trained before it still parses
    later = {f.name: f.default for f in fields(cls) if f.default is not MISSING}
    cfg = {**later, **cfg}
    if missing := [n for n in names if n not in cfg]:
        raise DataConfigError(
            f"{where}: missing key(s) {missing}: every key is required (see "
            "conf/data/simulated.yaml for each one's meaning)"
        )
    return cfg


def _number(value: Any, where: str, minimum: float = 0.0) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or value < minimum:
        raise DataConfigError(f"{where} must be a number >= {minimum}, got {value!r}")
    return float(value)


def _integer(value: Any, where: str, minimum: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise DataConfigError(f"{where} must be an integer >= {minimum}, got {value!r}")
    return value


def _choice(value: Any, where: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise DataConfigError(f"{where} must be one of {list(choices)}, got {value!r}")
    return value


DEVICE_CACHE_MODES = ("auto", "on", "off")


def device_cache_mode(value: Any) -> str:
    """``auto``, ``on`` or ``off``; YAML reads a bare on/off as a boolean."""
    if isinstance(value, bool):
        return "on" if value else "off"
    mode = str(value).lower()
    if mode not in DEVICE_CACHE_MODES:
        raise DataConfigError(
            f"data.device_cache must be one of {DEVICE_CACHE_MODES}, got {value!r}"
        )
    return mode


def _accelerator(value: Any) -> str:
    # the trainer's accelerator (Lightning's names: cpu, gpu, cuda, mps, auto, ...)
    if not isinstance(value, str) or not value:
        raise DataConfigError(
            "data.device_cache_accelerator must name the trainer's accelerator (cpu, gpu, "
            f"auto; by default ${{oc.select:trainer.accelerator,cpu}}), got {value!r}"
        )
    return value


def _fraction(value: Any, where: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not 0 < value <= 1:
        raise DataConfigError(f"{where} must be in (0, 1], got {value!r}")
    return float(value)


def _flag(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise DataConfigError(f"{where} must be true or false, got {value!r}")
    return value


def _stream(name: str, cfg: Any) -> ImageStream | VectorStream:
    where = f"data.streams.{name}"
    if not SENSE_NAME.fullmatch(str(name)) or name in RESERVED_NAMES:
        raise DataConfigError(
            f"{where}: a sense's name must be a lowercase identifier ([a-z][a-z0-9_]*) other "
            f"than {list(RESERVED_NAMES)}, got {name!r}"
        )
    if not isinstance(cfg, dict):
        raise DataConfigError(f"{where} must be a mapping, got {cfg!r}")
    if "type" not in cfg:
        raise DataConfigError(f"{where}: missing key 'type' ({' or '.join(SENSE_TYPES)})")
    sense_type = _choice(cfg["type"], f"{where}.type", tuple(SENSE_TYPES))
    c = _section({k: v for k, v in cfg.items() if k != "type"}, where, SENSE_TYPES[sense_type])
    if sense_type == "image":
        # box_config builds on this module's checks: imported here, not above
        from fillsense.ingest.box_config import parse_box

        if not isinstance(c["topic"], str) or not c["topic"]:
            raise DataConfigError(f"{where}.topic must name the camera topic, got {c['topic']!r}")
        every_nth = _integer(c["every_nth"], f"{where}.every_nth", 1)
        return ImageStream(c["topic"], every_nth, parse_box(c["box"], where))
    try:
        return VectorStream(tuple(sources_from_config(name, c)))
    except FieldError as e:
        raise DataConfigError(str(e)) from None


def _held(cfg: Any, vector: set[str]) -> HeldConfig:
    c = _section(cfg, "data.held", HeldConfig)
    method = _choice(c["method"], "data.held.method", HELD_METHODS)
    numbers = {
        k: _number(c[k], f"data.held.{k}")
        for k in ("baseline_s", "on_threshold", "off_threshold", "min_duration_s", "smooth_s")
    }
    if method == "force":
        if c["modality"] not in vector:
            raise DataConfigError(
                f"data.held.method=force reads data.held.modality={c['modality']!r}, which is "
                f"not a selected vector sense ({sorted(vector)}); select it, or use "
                "data.held.method=manifest"
            )
        if numbers["off_threshold"] > numbers["on_threshold"]:
            raise DataConfigError("data.held.off_threshold must not exceed on_threshold")
    return HeldConfig(method=method, modality=c["modality"], **numbers)


def _sync(cfg: Any, modalities: tuple[str, ...]) -> SyncConfig:
    c = _section(cfg, "data.sync", SyncConfig)
    lead = c["lead"] or None
    if lead is not None and lead not in modalities:
        raise DataConfigError(
            f"data.sync.lead={lead!r} is not a selected modality "
            f"{list(modalities)}; set it to one of them or null"
        )
    return SyncConfig(
        lead,
        _number(c["slop_ms"], "data.sync.slop_ms"),
        _number(c["window_ms"], "data.sync.window_ms"),
    )


def _preprocess(cfg: Any) -> PreprocessConfig:
    c = _section(cfg, "data.preprocess", PreprocessConfig)
    return PreprocessConfig(
        image_size=_integer(c["image_size"], "data.preprocess.image_size", 8),
        margin=_number(c["margin"], "data.preprocess.margin"),
        invert=_flag(c["invert"], "data.preprocess.invert"),
    )


@lru_cache(maxsize=64)
def _say_moved(line: str) -> None:  # once per process: old runs' configs are parsed often
    log.warning("%s (formats/legacy_keys.py): read as the new key", line)


def _split(cfg: Any) -> SplitConfig:
    c = _section(cfg, "data.split", SplitConfig)
    fraction = c["val_fraction"]
    if not isinstance(fraction, int | float) or isinstance(fraction, bool) or not 0 < fraction < 1:
        raise DataConfigError(f"data.split.val_fraction must be in (0, 1), got {fraction!r}")
    method = c["method"]
    if not isinstance(method, str) or not method:
        # which methods exist is the splitters' to say (data/splits.py), when the data loads
        raise DataConfigError(f"data.split.method must name a split method, got {method!r}")
    group = c["group"]
    if group is not None and (not isinstance(group, str) or not group):
        raise DataConfigError(
            f"data.split.group must be a column of the manifest (e.g. instance), got {group!r}"
        )
    folds, fold = c["folds"], c["fold"]
    if folds is not None:
        folds = _integer(folds, "data.split.folds", 2)
    if not isinstance(fold, int) or isinstance(fold, bool) or not 0 <= fold < (folds or 1):
        raise DataConfigError(
            f"data.split.fold must be an integer in [0, data.split.folds) "
            f"({'0' if folds is None else f'0..{folds - 1}'}), got {fold!r}"
        )
    fold_seed = _integer(c["fold_seed"], "data.split.fold_seed", 0)
    return SplitConfig(method, float(fraction), group, folds, fold, fold_seed)


def parse_data_config(data: dict[str, Any]) -> DataConfig:
    """``data`` is the composed ``data`` config as a plain dict (resolved); ``_target_`` is
    Hydra's and ignored; the keys of older configs are read as their new ones
    (``formats.legacy_keys``). Raises DataConfigError naming the key."""
    data, moved = renamed_in(dict(data), "data")
    for line in moved:
        _say_moved(line)
    c = _section({k: v for k, v in data.items() if k != HYDRA_TARGET}, "data", DataConfig)
    classes = c["class_names"]
    if (
        not isinstance(classes, list | tuple)
        or len(classes) < 2
        or len(set(classes)) != len(classes)
    ):
        raise DataConfigError(
            f"data.class_names must list at least 2 distinct classes, got {classes!r}"
        )
    raw_streams = c["streams"]
    if not isinstance(raw_streams, dict):
        raise DataConfigError(
            f"data.streams must map each sense to its topics, got {raw_streams!r}"
        )
    streams = {name: _stream(name, s) for name, s in raw_streams.items()}
    mods = c["modalities"]
    if not isinstance(mods, list | tuple) or not mods or len(set(mods)) != len(mods):
        raise DataConfigError(
            f"data.modalities must list distinct senses of data.streams {list(streams)}, "
            f"got {mods!r}"
        )
    for m in mods:
        if m not in streams:
            raise DataConfigError(
                f"data.modalities has {m!r} but data.streams.{m} is not configured: add it "
                f"(type image or vector, its topic and fields); configured: {list(streams)}"
            )
    mods = tuple(m for m in streams if m in mods)
    vector = {m for m in mods if isinstance(streams[m], VectorStream)}
    for key in ("dataset_dir", "cache_dir"):
        if not isinstance(c[key], str | Path) or not str(c[key]):
            raise DataConfigError(f"data.{key} must be a folder, got {c[key]!r}")
    return DataConfig(
        dataset_dir=Path(c["dataset_dir"]).expanduser(),
        cache_dir=Path(c["cache_dir"]).expanduser(),
        modalities=mods,
        class_names=tuple(classes),
        streams=streams,
        time_base=_choice(c["time_base"], "data.time_base", TIME_BASES),
        held=_held(c["held"], vector),
        sync=_sync(c["sync"], mods),
        preprocess=_preprocess(c["preprocess"]),
        split=_split(c["split"]),
        seed=_integer(c["seed"], "data.seed", 0),
        ingest_workers=_integer(c["ingest_workers"], "data.ingest_workers", 1),
        on_bad_recording=_choice(c["on_bad_recording"], "data.on_bad_recording", ON_BAD_RECORDING),
        batch_size=_integer(c["batch_size"], "data.batch_size", 1),
        num_workers=_integer(c["num_workers"], "data.num_workers", 0),
        pin_memory=_flag(c["pin_memory"], "data.pin_memory"),
        device_cache=device_cache_mode(c["device_cache"]),
        device_cache_fraction=_fraction(c["device_cache_fraction"], "data.device_cache_fraction"),
        device_cache_accelerator=_accelerator(c["device_cache_accelerator"]),
        causal=_flag(c["causal"], "data.causal"),
    )

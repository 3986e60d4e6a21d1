"""Where a camera's container is, frame by frame: the box source of a camera sense
(``data.streams.<camera>.box``), parsed. ``source`` picks one of the sections beside it, so
that ``data.streams.vision.box.source=tf`` is one override; only the picked section changes
what ingestion makes (and the cache key). docs/bags.md#the-containers-box says what each
does with a frame it has no box for."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from fillsense.ingest.data_config import DataConfigError, _number, _section


@dataclass(frozen=True)
class AnnotationsBox:
    """COCO boxes drawn on the frames (``file`` in the dataset folder), interpolated between
    annotated frames at most ``tolerance_ms`` apart (the offline rules)."""

    file: str
    tolerance_ms: float


@dataclass(frozen=True)
class TfBox:
    """The robot's own kinematics: ``hand_frame``'s pose in ``camera_frame`` (``/tf`` and
    ``/tf_static``) at each frame's stamp, a box around the hand (``offset`` of its centre and
    ``size``, in the hand frame, metres) projected by the CameraInfo's model."""

    tf_topic: str
    tf_static_topic: str
    camera_info: str
    hand_frame: str
    camera_frame: str
    offset: tuple[float, float, float]
    size: tuple[float, float, float]


@dataclass(frozen=True)
class DetectionsBox:
    """A detector's vision_msgs/Detection2DArray on ``topic``: its detection of ``class_id``
    with the highest score (any class where null); a frame without one takes the last box at
    most ``hold_ms`` before it (0: the frame is dropped and counted)."""

    topic: str
    class_id: str | None
    hold_ms: float


@dataclass(frozen=True)
class FixedBox:
    """One box, ``[x, y, w, h]`` in full-frame pixels, for every frame."""

    box: tuple[float, float, float, float] | None


# the shipped tolerance: what an annotations file given to a camera of another source uses
DEFAULT_TOLERANCE_MS = 400.0
SECTIONS = {"annotations": AnnotationsBox, "tf": TfBox, "detections": DetectionsBox}
SECTIONS["fixed"] = FixedBox
SOURCES = tuple(SECTIONS)


@dataclass(frozen=True)
class BoxConfig:
    source: str
    sections: dict[str, Any]  # each configured section's settings, by source

    @property
    def settings(self) -> Any:
        return self.sections[self.source]

    def fingerprint(self) -> dict[str, Any]:
        """The picked source and its settings: what the boxes depend on (the cache key)."""
        return {"source": self.source, **asdict(self.settings)}

    def topics(self, where: str) -> dict[str, str]:
        """The topics the source reads besides the camera -> their keys (``where``: the
        camera's, e.g. data.streams.vision)."""
        s = self.settings
        if isinstance(s, TfBox):
            keys = ("tf_topic", "tf_static_topic", "camera_info")
            return {getattr(s, k): f"{where}.box.tf.{k}" for k in keys}
        if isinstance(s, DetectionsBox):
            return {s.topic: f"{where}.box.detections.topic"}
        return {}


def _name(value: Any, where: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise DataConfigError(f"{where} must name {what}, got {value!r}")
    return value


def _triple(value: Any, where: str, positive: bool) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise DataConfigError(f"{where} must be [x, y, z] in metres (hand frame), got {value!r}")
    out = []
    for v in value:
        if not isinstance(v, int | float) or isinstance(v, bool) or (positive and v <= 0):
            raise DataConfigError(
                f"{where} must be [x, y, z] of {'positive ' if positive else ''}numbers "
                f"in metres, got {value!r}"
            )
        out.append(float(v))
    return out[0], out[1], out[2]


def _parse_section(source: str, cfg: Any, where: str) -> Any:
    c = _section(cfg, where, SECTIONS[source])
    if source == "annotations":
        return AnnotationsBox(
            _name(c["file"], f"{where}.file", "the boxes' COCO file in data.dataset_dir"),
            _number(c["tolerance_ms"], f"{where}.tolerance_ms"),
        )
    if source == "tf":
        names = {
            "tf_topic": "the tf2_msgs/TFMessage topic (/tf)",
            "tf_static_topic": "the latched tf2_msgs/TFMessage topic (/tf_static)",
            "camera_info": "the camera's sensor_msgs/CameraInfo topic",
            "hand_frame": "the frame of the hand that holds the container",
            "camera_frame": "the camera's optical frame (the images' frame_id)",
        }
        return TfBox(
            **{k: _name(c[k], f"{where}.{k}", what) for k, what in names.items()},
            offset=_triple(c["offset"], f"{where}.offset", positive=False),
            size=_triple(c["size"], f"{where}.size", positive=True),
        )
    if source == "detections":
        class_id = c["class_id"]
        if class_id is not None and not isinstance(class_id, str | int):
            raise DataConfigError(f"{where}.class_id must be a class id or null, got {class_id!r}")
        return DetectionsBox(
            _name(c["topic"], f"{where}.topic", "the vision_msgs/Detection2DArray topic"),
            None if class_id is None else str(class_id),
            _number(c["hold_ms"], f"{where}.hold_ms"),
        )
    box = c["box"]
    if box is not None:
        if not isinstance(box, list | tuple) or len(box) != 4:
            raise DataConfigError(f"{where}.box must be null or [x, y, w, h] pixels, got {box!r}")
        box = tuple(_number(v, f"{where}.box[]") for v in box)
        if box[2] <= 0 or box[3] <= 0:
            raise DataConfigError(f"{where}.box must have a positive width and height, got {box!r}")
    return FixedBox(box)


def parse_box(cfg: Any, where: str) -> BoxConfig:
    """``cfg``: a camera's ``box`` mapping (``where``: its key)."""
    where = f"{where}.box"
    if not isinstance(cfg, dict):
        raise DataConfigError(
            f"{where} must be a mapping with source ({' | '.join(SOURCES)}) and its settings, "
            f"got {cfg!r}"
        )
    if unknown := sorted(set(cfg) - {"source", *SOURCES}):
        raise DataConfigError(f"{where}: unknown key(s) {unknown}; known: source, {list(SOURCES)}")
    source = cfg.get("source")
    if source not in SOURCES:
        raise DataConfigError(f"{where}.source must be one of {list(SOURCES)}, got {source!r}")
    if cfg.get(source) is None:
        keys = [f.name for f in fields(SECTIONS[source])]
        raise DataConfigError(
            f"{where}.source={source} needs its settings in {where}.{source} ({keys}; see "
            "conf/data/simulated.yaml)"
        )
    sections = {
        s: _parse_section(s, c, f"{where}.{s}")
        for s, c in cfg.items()
        if s in SECTIONS and c is not None
    }
    if source == "fixed" and sections["fixed"].box is None:
        raise DataConfigError(
            f"{where}.source=fixed needs {where}.fixed.box: [x, y, w, h] in full-frame pixels "
            "(or --fixed-box X Y W H on predict, stream and export)"
        )
    return BoxConfig(source, sections)

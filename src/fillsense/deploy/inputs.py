"""What a model needs of a new recording, resolved in one place for predict, the live
classifier (``LiftClassifier.from_run``, ``from_export``) and export:

- the ingestion settings of its data config, with two changes a new recording needs:
  ``held.method=manifest`` becomes the force rule (a new recording, and a robot, has no
  manifest row), and a camera the model does not read is kept for its stamps alone
  (``IngestSettings.stamps_only``: it still leads the synchronisation, so the samples are
  the very samples of the training cache, but no frame of it is decoded or cropped);
- the container's boxes of each camera the model does read: from annotations (one COCO file
  or ``Boxes`` for every camera, or one per camera), else the data config's
  ``preprocess.fixed_box`` on frames of a known size. Other box sources join in ``_boxes``.

A model is a trained run (``rundir.load.TrainedRun``) or an export's sidecar (its
``model.json``, as ``ExportedModel.info`` holds it)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from fillsense.bags.reader import Bag, BagReadError
from fillsense.ingest import DataConfigError, IngestSettings, ingest_settings, parse_data_config
from fillsense.ingest.annotations import AnnotationError, Boxes, FixedBox
from fillsense.ingest.data_config import DataConfig
from fillsense.ingest.images import ImageError, decode, image_size
from fillsense.rundir.load import TrainedRun

log = logging.getLogger(__name__)

BoxSource = Boxes | FixedBox
# what annotations may be: a COCO file or its boxes for every camera the model reads, or
# {image sense: either} per camera
Annotations = str | Path | BoxSource | Mapping[str, str | Path | BoxSource] | None


class InputsError(ValueError):
    """A model's inputs that cannot be resolved; says what to pass or set."""


@dataclass(frozen=True)
class ResolvedInputs:
    """``settings``: what ingestion of a new recording applies (``settings.cropped``: the
    cameras the model reads; ``settings.stamps_only``: those it does not); ``boxes``: each
    cropped camera's boxes, what ``ingest_recording`` and ``CausalIngest`` take."""

    settings: IngestSettings
    boxes: dict[str, BoxSource]


def resolve_inputs(
    model: TrainedRun | Mapping[str, Any],
    annotations: Annotations = None,
    frame_size: tuple[int, int] | None = None,
    recording: Path | None = None,
    *,
    with_boxes: bool = True,
) -> ResolvedInputs:
    """The inputs of ``model`` (a trained run, or an export's sidecar). ``frame_size``
    (width, height): the camera's, for the fixed box; else ``recording``'s first frame of
    each camera gives it. ``with_boxes`` False: the settings alone (an export: the consumer
    brings the boxes)."""
    data, senses, name = _model(model)
    try:
        parsed = _held_for_new_recordings(parse_data_config(data), data, name)
        settings = ingest_settings(parsed)
    except DataConfigError as e:
        raise InputsError(f"{name}: its data config does not parse: {e}") from None
    if unknown := [m for m in senses if m not in settings.modalities]:
        raise InputsError(
            f"{name} reads {unknown}, which its data config does not select "
            f"(data.modalities {list(settings.modalities)})"
        )
    settings = replace(settings, stamps_only=tuple(m for m in settings.images if m not in senses))
    boxes = _boxes(settings, parsed, annotations, frame_size, recording) if with_boxes else {}
    return ResolvedInputs(settings, boxes)


def _model(model: TrainedRun | Mapping[str, Any]) -> tuple[dict, list[str], str]:
    """The model's data config (a plain dict), the senses it reads, and its name."""
    if isinstance(model, TrainedRun):
        data = OmegaConf.to_container(model.cfg.data, resolve=True)
        return data, list(model.modalities), f"the run {model.path}"
    if isinstance(model, Mapping) and "data" in model and "senses" in model:
        where = (model.get("run") or {}).get("path")
        return dict(model["data"]), [s["name"] for s in model["senses"]], f"the export of {where}"
    raise TypeError(f"a trained run or an export's sidecar (model.json), got {type(model)}")


def _held_for_new_recordings(parsed: DataConfig, data: dict, name: str) -> DataConfig:
    """``held.method=manifest`` as the force rule on ``held.modality`` (the run's thresholds),
    or none where the data has no such vector sense; any other rule as it is."""
    if parsed.held.method != "manifest":
        return parsed
    force = parsed.held.modality
    method = (
        "force" if force in parsed.modalities and parsed.sense_type(force) == "vector" else "none"
    )
    log.warning(
        "%s used data.held.method=manifest, and a new recording has no manifest row: %s",
        name,
        f"the held phase comes from the force rule on {force} (data.held's thresholds)"
        if method == "force"
        else f"every sample counts as held (data.held.modality={force!r} is not a selected "
        "vector sense)",
    )
    return parse_data_config({**data, "held": {**data["held"], "method": method}})


def _boxes(
    s: IngestSettings,
    parsed: DataConfig,
    annotations: Annotations,
    frame_size: tuple[int, int] | None,
    recording: Path | None,
) -> dict[str, BoxSource]:
    """Each cropped camera's boxes: its annotations, else the fixed box."""
    if annotations is None:
        given: Mapping = {}
    elif isinstance(annotations, Mapping):
        given = annotations
        if unknown := sorted(set(given) - set(s.images)):
            raise InputsError(
                f"annotations name {unknown}, not an image sense of the data "
                f"({list(s.images)}): the SENSE of --annotations SENSE=FILE is a camera's"
            )
    else:
        given = {m: annotations for m in s.cropped}
    out: dict[str, BoxSource] = {}
    fixed = parsed.preprocess.fixed_box
    for m, camera in s.cropped.items():
        if m in given:
            out[m] = _loaded(given[m])
        elif fixed is not None and (
            size := frame_size or _first_frame_size(recording, camera.topic, s.time_base)
        ):
            out[m] = FixedBox(list(fixed), tuple(size))
        else:
            raise InputsError(
                f"{m} (camera {camera.topic}) needs the container's box on each frame: pass "
                "--annotations (a COCO file of the frames, e.g. from fillsense.export_frames "
                "and CVAT; [SENSE=]FILE per camera), or set data.preprocess.fixed_box in the "
                "data config"
                + ("" if recording else " and give the camera's frame size (--frame-size W H)")
                + "; or use a model of a strategy without a camera (e.g. tactile, proprio, or "
                "a fusion with modalities=[tactile,proprio]), which needs no box"
            )
    return out


def _loaded(given: str | Path | BoxSource) -> BoxSource:
    if not isinstance(given, str | Path):
        return given
    try:
        return Boxes.load(Path(given))
    except AnnotationError as e:
        raise InputsError(str(e)) from None


def _first_frame_size(recording: Path | None, topic: str, time_base: str) -> tuple[int, int] | None:
    """(width, height) of the recording's first frame on ``topic`` (None: no recording)."""
    if recording is None:
        return None
    try:
        for _, _, _, msg in Bag(recording).messages([topic], time_base, lazy=[topic]):
            frame = msg.decode()
            if size := image_size(frame):
                return size
            img, _ = decode(frame)
            return img.shape[1], img.shape[0]
    except (BagReadError, ImageError) as e:
        raise InputsError(f"{recording}: cannot read a frame to size the fixed box: {e}") from None
    raise InputsError(
        f"{recording}: no frame on {topic} to size data.preprocess.fixed_box by; pass the "
        "camera's frame size (--frame-size W H)"
    )

"""What a model needs of a new recording, resolved in one place for predict, the live
classifier (``LiftClassifier.from_run``, ``from_export``) and export:

- the ingestion settings of its data config, with two changes a new recording needs:
  ``held.method=manifest`` becomes the force rule (a new recording, and a robot, has no
  manifest row), and a camera the model does not read is kept for its stamps alone
  (``IngestSettings.stamps_only``: it still leads the synchronisation, so the samples are
  the very samples of the training cache, but no frame of it is decoded or cropped);
- the box source of each camera the model does read (``ingest.box_sources``): annotations
  given here (one COCO file or ``Boxes`` for every camera, or one per camera) win; else the
  camera's ``box.source`` of the data config: ``tf`` and ``detections`` read the robot's own
  topics, ``fixed`` its box (``fixed_box`` here: the same box for every camera, what
  ``--fixed-box`` gives predict, stream and export); a camera of ``source: annotations`` with
  none given takes ``box.fixed.box`` where it is set (what ``preprocess.fixed_box`` was).

A model is a trained run (``rundir.load.TrainedRun``) or an export's sidecar (its
``model.json``, as ``ExportedModel.info`` holds it)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from fillsense.formats.legacy_keys import renamed_in
from fillsense.ingest import DataConfigError, IngestSettings, ingest_settings, parse_data_config
from fillsense.ingest.annotations import AnnotationError, Boxes, FixedBox
from fillsense.ingest.box_sources import DetectionBoxes, TfBoxes
from fillsense.ingest.data_config import DataConfig
from fillsense.rundir.load import TrainedRun

log = logging.getLogger(__name__)

BoxSource = Boxes | FixedBox | TfBoxes | DetectionBoxes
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
    *,
    fixed_box: tuple[float, float, float, float] | None = None,
    with_boxes: bool = True,
) -> ResolvedInputs:
    """The inputs of ``model`` (a trained run, or an export's sidecar). ``fixed_box``
    [x, y, w, h]: every camera's source becomes ``fixed`` with this box; ``frame_size``
    (width, height): a fixed box's frames (else each frame's header says it). ``with_boxes``
    False: the settings alone (an export's: the consumer brings the boxes)."""
    data, senses, name = _model(model)
    if fixed_box is not None:
        data = with_fixed_box(data, fixed_box)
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
    boxes = _boxes(settings, annotations, frame_size) if with_boxes else {}
    return ResolvedInputs(settings, boxes)


def with_fixed_box(data: Mapping[str, Any], box) -> dict[str, Any]:
    """A data config (a plain dict) whose every camera's box source is ``fixed`` at ``box``
    [x, y, w, h] (full-frame pixels)."""
    if len(box) != 4 or any(not isinstance(v, int | float) for v in box):
        raise InputsError(f"--fixed-box takes X Y W H in pixels, got {list(box)}")
    data, _ = renamed_in(dict(data), "data")  # an older config's keys, where the box now lies
    for stream in (data.get("streams") or {}).values():
        if isinstance(stream, dict) and stream.get("type") == "image":
            stream["box"] = {
                **(stream.get("box") or {}),
                "source": "fixed",
                "fixed": {"box": [float(v) for v in box]},
            }
    return data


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
    s: IngestSettings, annotations: Annotations, frame_size: tuple[int, int] | None
) -> dict[str, BoxSource]:
    """Each cropped camera's box source: annotations given, else its data config's."""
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
    for m, camera in s.cropped.items():
        box, fixed = camera.box, camera.box.sections.get("fixed")
        if m in given:
            out[m] = _loaded(given[m])
        elif box.source == "tf":
            out[m] = TfBoxes(box.settings)
        elif box.source == "detections":
            out[m] = DetectionBoxes(box.settings)
        elif fixed is not None and fixed.box is not None:
            out[m] = FixedBox(list(fixed.box), frame_size)
        else:
            raise InputsError(
                f"{m} (camera {camera.topic}) needs the container's box on each frame, and "
                f"its data config's data.streams.{m}.box.source is annotations: pass "
                "--annotations (a COCO file of the frames, e.g. from fillsense.export_frames "
                "and CVAT; [SENSE=]FILE per camera) or --fixed-box X Y W H; or train with "
                f"data.streams.{m}.box.source=tf (the robot's /tf and CameraInfo) or "
                "detections (a detector's boxes); or use a model of a strategy without a "
                "camera (e.g. tactile, proprio, or a fusion with modalities=[tactile,proprio]), "
                "which needs no box (docs/bags.md#the-containers-box)"
            )
    return out


def _loaded(given: str | Path | BoxSource) -> BoxSource:
    if not isinstance(given, str | Path):
        return given
    try:
        return Boxes.load(Path(given))
    except AnnotationError as e:
        raise InputsError(str(e)) from None

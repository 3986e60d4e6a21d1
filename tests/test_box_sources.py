"""The box sources of a camera (``data.streams.<camera>.box``): the transform buffer, the
CameraInfo's projection against OpenCV's, the detector's pick, the old keys, and tf end to
end on a dataset without an annotations file."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from types import SimpleNamespace as NS

import cv2
import numpy as np
import pytest

from conftest import data_config, stream_verdicts, train_config
from fillsense.ingest import ingest_settings, parse_data_config
from fillsense.ingest.box_sources import DetectionBoxes, Track, crop, pick_detection, track
from fillsense.ingest.camera_model import CameraModel
from fillsense.ingest.images import FrameSizeError
from fillsense.ingest.transforms import (
    Extrapolation,
    NotConnected,
    TransformBuffer,
    UnknownFrame,
    quaternion_matrix,
)

TF = "data.streams.vision.box.source=tf"


def _q(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[axis * np.sin(angle / 2), np.cos(angle / 2)]


def test_the_transform_buffer_chains_interpolates_and_cuts_off():
    buf = TransformBuffer()
    # base -> hand moves (two stamps, a quarter turn about z apart), base -> mount -> camera fixed
    buf.add_transform("base", "hand", 100, _q([0, 0, 1], 0.0), np.array([1.0, 0, 0]), False)
    buf.add_transform("base", "hand", 200, _q([0, 0, 1], np.pi / 2), np.array([3.0, 0, 0]), False)
    buf.add_transform("base", "mount", 0, _q([1, 0, 0], np.pi), np.array([0, 0, 1.0]), True)
    buf.add_transform("mount", "camera", 0, _q([0, 0, 1], 0.0), np.array([0, 0.5, 0]), True)
    rot, pos = buf.lookup("camera", "hand", 150)  # halfway: lerp and slerp
    half = quaternion_matrix(_q([0, 0, 1], np.pi / 4))
    mount = quaternion_matrix(_q([1, 0, 0], np.pi))
    # x_base = R_hand x + t_hand = R_mount (x_cam + [0, .5, 0]) + [0, 0, 1]
    want_rot = mount.T @ half
    want_pos = mount.T @ (np.array([2.0, 0, 0]) - [0, 0, 1.0]) - [0, 0.5, 0]
    np.testing.assert_allclose(rot, want_rot, atol=1e-12)  # float64 of the same product
    np.testing.assert_allclose(pos, want_pos, atol=1e-12)
    np.testing.assert_allclose(
        buf.lookup("camera", "hand", 200)[1], mount.T @ [3, 0, -1.0] - [0, 0.5, 0]
    )
    assert buf.latest("camera", "hand") == 200
    # the causal cut-off: transforms after it do not exist, and nothing is extrapolated
    with pytest.raises(Extrapolation, match=r"base -> hand at 150 ns.*cut-off 120"):
        buf.lookup("camera", "hand", 150, until=120)
    np.testing.assert_allclose(
        buf.lookup("camera", "hand", 100, until=120)[1], mount.T @ [1, 0, -1.0] - [0, 0.5, 0]
    )
    with pytest.raises(Extrapolation, match="span 100..200"):
        buf.lookup("camera", "hand", 250)
    with pytest.raises(UnknownFrame, match=r"'right_hand'.*\['base', 'camera', 'hand', 'mount'\]"):
        buf.lookup("camera", "right_hand", 150)
    buf.add_transform("odom", "wheel", 0, _q([0, 0, 1], 0.0), np.zeros(3), True)
    with pytest.raises(NotConnected, match="'wheel' .*'camera'"):
        buf.lookup("camera", "wheel", 150)


def _camera_info(model: str, d: list[float]) -> NS:
    return NS(
        header=NS(frame_id="cam"),
        width=640,
        height=360,
        distortion_model=model,
        d=d,
        k=[300.0, 0, 321.5, 0, 305.0, 178.25, 0, 0, 1],
        binning_x=0,
        binning_y=0,
        roi=NS(width=0, height=0),
    )


def test_the_projection_is_opencvs():
    rng = np.random.default_rng(0)
    # up to 70 degrees off the axis: a 110-degree fish-eye's corners and beyond
    angle, turn = rng.uniform(0, np.radians(70), 200), rng.uniform(0, 2 * np.pi, 200)
    depth = rng.uniform(0.2, 3.0, 200)
    pts = (
        np.c_[np.tan(angle) * np.cos(turn), np.tan(angle) * np.sin(turn), np.ones(200)]
        * depth[:, None]
    )
    zero = np.zeros(3)
    fish = CameraModel.from_message(
        _camera_info("equidistant", [-0.02, 0.003, 0.001, -0.0005]), "/i"
    )
    want = cv2.fisheye.projectPoints(pts[:, None], zero, zero, fish.k, fish.d)[0][:, 0]
    # float64 along two paths (numpy's and OpenCV's): equal to well under a micro-pixel
    np.testing.assert_allclose(fish.project(pts), want, rtol=0, atol=1e-6)
    near = pts[angle < np.radians(50)]  # the radial polynomial's range of a normal lens
    pinhole = CameraModel.from_message(
        _camera_info("plumb_bob", [0.1, -0.05, 1e-3, -2e-3, 0.01]), "/i"
    )
    want = cv2.projectPoints(near, zero, zero, pinhole.k, pinhole.d)[0][:, 0]
    np.testing.assert_allclose(pinhole.project(near), want, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match=r"/i: distortion_model 'fov' is not supported"):
        CameraModel.from_message(_camera_info("fov", [0.1]), "/i")


def _detections(*dets) -> NS:
    def det(cls, score, cx, cy, w, h):
        hyp = NS(hypothesis=NS(class_id=cls, score=score))
        return NS(results=[hyp], bbox=NS(center=NS(position=NS(x=cx, y=cy)), size_x=w, size_y=h))

    return [det(*d) for d in dets]


def test_the_detection_is_picked_by_class_else_score_and_held():
    dets = _detections(("cup", 0.9, 100, 50, 20, 10), ("bottle", 0.6, 200, 80, 40, 60))
    dets += _detections(("bottle", 0.7, 210, 90, 40, 60))
    msg = NS(detections=dets)
    assert pick_detection(msg, None) == (90, 45, 20, 10)  # the highest score of any class
    assert pick_detection(msg, "bottle") == (190, 60, 40, 60)
    assert pick_detection(msg, "can") is None
    box = (
        parse_data_config(data_config("/d", "/c", ["data.streams.vision.box.source=detections"]))
        .streams["vision"]
        .box
    )
    source = DetectionBoxes(box.settings)
    tr = track(source, box, "rec", 40e6, live=False)

    def array(stamp: int, dets) -> NS:
        return NS(header=NS(stamp=NS(sec=0, nanosec=stamp)), detections=dets)

    tr.observe("/detections", array(1_000_000, dets))
    tr.observe("/detections", array(3_000_000, []))  # a frame the detector found nothing on
    assert tr.box(1_000_000, causal=True) == (90, 45, 20, 10)
    assert tr.box(3_000_000, causal=True) == "no detection"  # hold_ms 0: dropped, counted
    assert not tr.ready(4_000_000) and tr.ready(3_000_000)
    tr.cfg = type(tr.cfg)(tr.cfg.topic, None, 2.5)  # hold the last box 2.5 ms
    assert tr.box(3_000_000, causal=False) == (90, 45, 20, 10)
    assert tr.box(3_600_000, causal=False) == "no detection"  # 2.6 ms after the last box


def test_a_frame_of_another_size_than_the_camera_info_is_an_error():
    ok, jpeg = cv2.imencode(".jpg", np.zeros((36, 64, 3), np.uint8))
    frame = NS(format="jpeg", data=jpeg.tobytes())
    tr = Track()
    tr.frame_size, tr.size_from = (640, 360), "the CameraInfo on /info"
    s = NS(image_size=8, margin=0.1, invert=False)
    with pytest.raises(
        FrameSizeError, match=r"/cam: a frame is 64x36, the CameraInfo on /info says 640x360"
    ):
        crop(tr, frame, (1, 1, 10, 10), s, "/cam")
    tr.frame_size = (64, 36)
    assert crop(tr, frame, (1, 1, 10, 10), s, "/cam").shape == (8, 8, 3)


def test_the_old_box_keys_read_as_the_new_ones(tmp_path):
    from fillsense.formats.legacy_keys import old_names
    from fillsense.rundir.scan import setting

    new = data_config(tmp_path, tmp_path / "cache")
    old = json.loads(json.dumps(new))
    vision = old["streams"]["vision"]
    vision["annotations"] = vision.pop("box")["annotations"]["file"]
    old["preprocess"] |= {"box_tolerance_ms": 400.0, "fixed_box": [1, 2, 3, 4]}
    parsed = parse_data_config(old)
    box = parsed.streams["vision"].box
    assert box.source == "annotations" and box.sections["fixed"].box == (1, 2, 3, 4)
    assert (
        ingest_settings(parsed).fingerprint()
        == ingest_settings(parse_data_config(new)).fingerprint()
    )
    assert old_names("data.streams.vision.box.fixed.box") == ("data.preprocess.fixed_box",)
    assert (
        setting(
            {"data.streams.vision.annotations": "a.json"},
            "data.streams.vision.box.annotations.file",
        )
        == "a.json"
    )
    assert setting({}, "data.streams.scene.box.source") == "annotations"  # an older run's


@pytest.fixture(scope="module")
def unannotated(tiny_dataset: Path, tmp_path_factory) -> Path:
    """The tiny dataset without its annotations file (its bags linked, not copied)."""
    root = tmp_path_factory.mktemp("unannotated")
    (root / "recordings").symlink_to(tiny_dataset / "recordings")
    shutil.copy(tiny_dataset / "manifest.csv", root / "manifest.csv")
    return root


def test_tf_trains_predicts_streams_and_exports_without_annotations(unannotated, tmp_path):
    """box.source=tf end to end on the tiny dataset with its annotations file removed: the
    training cache, predict (the same samples and predictions as the run's validation rows:
    one ingestion) and the export's live classifier, all from the bags' /tf and CameraInfo."""
    from fillsense.apps.predict import predict
    from fillsense.apps.train import run
    from fillsense.deploy import export_run
    from fillsense.deploy.stream import LiftClassifier
    from fillsense.rundir.load import load_run

    tiny = {"dataset_dir": str(unannotated), "cache_dir": str(tmp_path / "cache")}
    shrink = [TF, "reference=none", "unimodal.vision.epochs=1"]
    run(train_config(tiny, tmp_path / "store", "vision", shrink), tmp_path / "run")
    (cache,) = (tmp_path / "cache").glob("*/meta.json")
    meta = json.loads(cache.read_text())
    assert meta["settings"]["images"]["vision"]["box"]["source"] == "tf"
    assert not any("box" in k for r in meta["recordings"].values() for k in r["dropped"])
    trained = load_run(tmp_path / "run")
    rec = json.loads((tmp_path / "run" / "split.json").read_text())["val_recordings"][0]
    bag = unannotated / "recordings" / rec
    (result,) = predict(trained, [bag])  # no annotations: the bag's own /tf and CameraInfo
    with open(tmp_path / "run" / "predictions.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["recording"] == rec]
    assert [s["stamp_ns"] for s in result["per_sample"]] == [int(r["stamp_ns"]) for r in rows]
    assert [s["pred"] for s in result["per_sample"]] == [r["pred"] for r in rows]
    export_run(trained, "torchscript", tmp_path / "ts")
    sidecar = json.loads((tmp_path / "ts" / "model.json").read_text())
    assert sidecar["ingestion"]["box_sources"]["vision"]["source"] == "tf"
    live = stream_verdicts(LiftClassifier.from_export(tmp_path / "ts"), bag, rec)
    assert len(live) > 0 and all(v.stamp_ns > 0 for v in live)
    # --fixed-box on an export (or a run): every camera's box, whatever the source
    fixed = LiftClassifier.from_export(tmp_path / "ts", fixed_box=(200, 60, 160, 160))
    assert fixed.boxes["vision"].box == (200, 60, 160, 160)


def _box_gap():
    import importlib.util

    from conftest import REPO

    spec = importlib.util.spec_from_file_location("box_gap", REPO / "benchmarks" / "box_gap.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_gap_measurement_s_fixed_box_and_paired_differences(tmp_path):
    """benchmarks/box_gap.py's pieces (the measurement itself trains for 40 minutes): a seed's
    fixed box is the union of its training lifts' boxes only, and each source is compared
    with the annotations on the same seeds, per sample and per lift."""
    gap = _box_gap()
    images, anns = [], []
    for i, (rec, box) in enumerate(
        [
            ("a", [10, 20, 30, 40]),
            ("a", [5, 25, 30, 40]),
            ("b", [50, 60, 10, 10]),
            ("c", [0, 0, 500, 500]),
        ]
    ):
        images.append(
            {"id": i, "recording": rec, "stamp_ns": 1000 * i, "width": 640, "height": 480}
        )
        anns.append({"id": i, "image_id": i, "bbox": box})
    (tmp_path / "a.json").write_text(json.dumps({"images": images, "annotations": anns}))
    boxes = gap.Boxes.load(tmp_path / "a.json")
    # c is held out: its huge box is not in the union of a's and b's
    assert gap.fixed_box({"val_recordings": ["c"]}, boxes) == [5.0, 20.0, 55.0, 50.0]
    assert gap.seeds_of("100-102") == [100, 101, 102] and gap.seeds_of("7,9") == [7, 9]

    def runs(accs, lifts, strategy="vision"):
        return [
            {"strategy": strategy, "seed": s, "accuracy": a, "lift_accuracy": b}
            for s, (a, b) in enumerate(zip(accs, lifts, strict=True))
        ]

    by_source = {
        "annotations": runs([0.5, 0.6, 0.7], [0.5, 0.5, 1.0]),
        "tf": runs([0.4, 0.6, 0.5], [0.5, 0.5, 0.5])[:2] + runs([0.9], [1.0], "mid_fusion"),
    }
    rows = gap.gap_rows(by_source, ["vision"])
    tf = {r["metric"]: r for r in rows if r["source"] == "tf"}
    # seeds 0 and 1 only (tf has no seed 2): -10 and 0 points
    assert tf["per sample"]["delta"] == pytest.approx(-5.0)
    assert tf["per sample"]["se"] == pytest.approx(5.0)
    assert tf["per lift"]["delta"] == pytest.approx(0.0) and tf["per sample"]["n_seeds"] == 2
    ann = [r for r in rows if r["source"] == "annotations"]
    assert [r["delta"] for r in ann] == [None, None] and ann[0]["mean"] == pytest.approx(60.0)
    md = gap.gap_md(rows)
    assert md[2].startswith("| vision | per sample | annotations | 60.0 ± 10.0 | 3 |")
    assert "| -5.0 ± 5.0 |" in md[4]

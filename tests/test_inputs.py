"""A verdict needs only the senses it uses (``deploy/inputs.py``): a model that reads no
camera needs no box and decodes no frame, while the camera still leads the synchronisation,
so its samples are the very samples it trained on; predict, the live classifier and export
resolve a model's inputs through one function."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import data_config, stream_verdicts, train_config
from fillsense.apps.predict import main as predict_main
from fillsense.apps.train import run
from fillsense.bags.reader import LazyMessage
from fillsense.deploy import export_run
from fillsense.deploy.inputs import InputsError, resolve_inputs
from fillsense.ingest import ingest_settings, parse_data_config
from fillsense.ingest.annotations import Boxes, FixedBox
from fillsense.ingest.recording import ingest_recording
from fillsense.rundir.load import load_run

# predict writes each probability rounded to 5 decimals (at most 5e-6 off) and
# predictions.csv to 6 (5e-7); the float32 net itself, on the same inputs in batches of
# another size, differs by about 1e-7. 1e-5 holds all three; a different sample, feature or
# normalisation moves a probability by far more (the tiny tactile net's differ by > 1e-3)
TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def tactile(tiny_cache_cfg, tmp_path_factory) -> Path:
    """A tactile run trained on the tiny cache (which holds every sense, the camera's crops
    too), whole lifts held out."""
    d = tmp_path_factory.mktemp("inputs")
    run(train_config(tiny_cache_cfg, d / "store", "tactile"), d / "run")
    return d / "run"


@pytest.fixture
def no_frame_decoded(monkeypatch):
    """A camera message decoded (even its CDR, let alone its JPEG) fails the test."""

    def refuse(self):
        raise AssertionError("a camera frame was decoded")

    monkeypatch.setattr(LazyMessage, "decode", refuse)


def _a_validation_bag(run_dir: Path, dataset: Path, into: Path) -> tuple[str, Path]:
    """A validation recording's bag, copied where no annotations file lies beside it."""
    rec = json.loads((run_dir / "split.json").read_text())["val_recordings"][0]
    bag = into / "bags" / rec
    shutil.copytree(dataset / "recordings" / rec, bag)
    return rec, bag


@pytest.mark.slow
def test_predict_of_a_tactile_run_reproduces_its_validation_rows_with_no_boxes(
    tactile, tiny_dataset, tmp_path, no_frame_decoded, capsys
):
    rec, bag = _a_validation_bag(tactile, tiny_dataset, tmp_path)
    out = tmp_path / "verdict.json"
    assert predict_main([str(tactile), str(bag), "--output", str(out)]) == 0, capsys.readouterr()
    result = json.loads(out.read_text())["recordings"][0]
    with open(tactile / "predictions.csv") as f:
        val = [r for r in csv.DictReader(f) if r["recording"] == rec]
    assert result["samples"] == len(val) > 0
    assert [s["stamp_ns"] for s in result["per_sample"]] == [int(r["stamp_ns"]) for r in val]
    assert [s["pred"] for s in result["per_sample"]] == [r["pred"] for r in val]
    names = load_run(tactile).class_names
    got = np.array([[s["probs"][c] for c in names] for s in result["per_sample"]])
    want = np.array([[float(r[f"prob_{c}"]) for c in names] for r in val])
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)


@pytest.mark.slow
def test_the_live_classifier_of_a_tactile_run_needs_no_box(
    tactile, tiny_dataset, tmp_path, caplog, monkeypatch
):
    from fillsense.deploy.stream import LiftClassifier

    rec, bag = _a_validation_bag(tactile, tiny_dataset, tmp_path)
    export_run(load_run(tactile), "torchscript", tmp_path / "ts")
    sidecar = json.loads((tmp_path / "ts" / "model.json").read_text())
    assert sidecar["ingestion"] == {
        "held": "force",
        "boxes": [],
        "box_sources": {},
        "stamps_only": ["vision"],
    }
    from_run = LiftClassifier.from_run(tactile)
    assert from_run.boxes == {} and from_run.settings.stamps_only == ("vision",)
    # the samples with the camera cropped too, under the same causal rules, each frame's box
    with_crops = replace(from_run.settings, stamps_only=())
    boxes = {"vision": Boxes.load(tiny_dataset / "annotations.json")}
    cropped = ingest_recording(bag, rec, None, boxes, with_crops)[0]

    with monkeypatch.context() as m:  # from here on, no camera frame is decoded
        m.setattr(LazyMessage, "decode", lambda self: pytest.fail("a camera frame was decoded"))
        assert "/head_camera/color/image_raw/compressed" in from_run.topics  # it leads
        verdicts = stream_verdicts(from_run, bag, rec)
        # a sidecar of a run that found the held phase in its manifest: a robot has none
        sidecar["data"]["held"]["method"] = "manifest"
        (tmp_path / "ts" / "model.json").write_text(json.dumps(sidecar))
        with caplog.at_level(logging.WARNING, logger="fillsense.deploy.inputs"):
            from_export = LiftClassifier.from_export(tmp_path / "ts")
        exported = stream_verdicts(from_export, bag, rec)
    assert "held.method=manifest" in caplog.text and "force rule on tactile" in caplog.text
    assert from_export.settings.held.method == "force"
    stamps = [v.stamp_ns for v in verdicts]
    assert stamps == cropped["lead_ns"].tolist() and len(stamps) > 0
    assert [v.stamp_ns for v in exported] == stamps
    np.testing.assert_allclose(
        np.stack([v.scores for v in exported]),
        np.stack([v.scores for v in verdicts]),
        rtol=0,
        atol=TOLERANCE,
    )
    assert exported[-1].label == verdicts[-1].label


def _sidecar(tmp_path: Path, senses: list[str], overrides: list[str] | None = None) -> dict:
    """What an export's model.json holds of its data and senses."""
    data = data_config(tmp_path / "dataset", tmp_path / "cache", overrides)
    return {"data": data, "senses": [{"name": m} for m in senses], "run": {"path": "RUN"}}


def test_only_the_cameras_a_model_reads_need_a_box(tmp_path: Path, tiny_dataset: Path):
    coco = tiny_dataset / "annotations.json"
    tactile = resolve_inputs(_sidecar(tmp_path, ["tactile"]))
    assert tactile.boxes == {} and tactile.settings.stamps_only == ("vision",)
    assert tactile.settings.lead == "vision" and tactile.settings.cropped == {}
    # a file of boxes given to a model without a camera is not needed, and not read
    assert resolve_inputs(_sidecar(tmp_path, ["tactile"]), tmp_path / "absent.json").boxes == {}
    fusion = _sidecar(tmp_path, ["vision", "tactile"])
    with pytest.raises(InputsError, match=r"vision \(camera .*--fixed-box.*without a camera"):
        resolve_inputs(fusion)
    with pytest.raises(InputsError, match=r"absent.json: no annotations file"):
        resolve_inputs(fusion, tmp_path / "absent.json")
    with pytest.raises(InputsError, match=r"name \['tactile'\], not an image sense"):
        resolve_inputs(fusion, {"tactile": coco})
    boxed = resolve_inputs(fusion, {"vision": coco})
    assert isinstance(boxed.boxes["vision"], Boxes) and boxed.settings.stamps_only == ()
    # a fixed box: of the data config, where annotations are its source and none are given
    # (what data.preprocess.fixed_box was), or its source; or --fixed-box, whatever the source
    fixed = _sidecar(tmp_path, ["vision"], ["data.streams.vision.box.fixed.box=[10,20,30,40]"])
    box = resolve_inputs(fixed, frame_size=(640, 360)).boxes["vision"]
    assert isinstance(box, FixedBox) and box.frame_size("any") == (640, 360)
    assert box.box == (10, 20, 30, 40)
    assert resolve_inputs(fixed).boxes["vision"].frame_size("any") is None  # each frame's own
    given = resolve_inputs(fusion, fixed_box=(1, 2, 3, 4))
    assert given.boxes["vision"].box == (1, 2, 3, 4)
    assert given.settings.images["vision"].box.fingerprint() == {
        "source": "fixed",
        "box": (1, 2, 3, 4),
    }
    # the cache's key never holds the new field: every cache crops every camera
    cache = ingest_settings(parse_data_config(fusion["data"]))
    assert "stamps_only" not in cache.fingerprint()
    assert "stamps_only" in tactile.settings.fingerprint()


def test_a_manifest_s_held_phase_becomes_the_force_rule(tmp_path: Path, caplog):
    manifest = _sidecar(tmp_path, ["tactile"], ["data.held.method=manifest"])
    with caplog.at_level(logging.WARNING, logger="fillsense.deploy.inputs"):
        s = resolve_inputs(manifest, with_boxes=False).settings
    assert s.held.method == "force" and s.held.on_threshold > 0
    assert "new recording has no manifest row" in caplog.text
    no_force = _sidecar(
        tmp_path, ["vision"], ["data.held.method=manifest", "data.modalities=[vision,proprio]"]
    )
    assert resolve_inputs(no_force, with_boxes=False).settings.held.method == "none"

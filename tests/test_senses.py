"""Senses are named by the data config: a robot of four senses of its own (a wrist
force-torque sensor and fingertip forces, two vector senses from different topics; a camera;
the joints) through ingestion, every kind of strategy, predict, robustness and the report."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import searched_data_config
from fillsense.bags import BagWriter
from fillsense.ingest import DataConfigError, ingest, ingest_settings, parse_data_config
from fillsense.utils import compose as fillsense_config

CLASSES = ["empty", "half", "full"]
RECORDINGS_PER_CLASS = 3
SAMPLES = 24  # per recording, at 10 Hz
SIDE = 24  # raw camera frames, px
WRIST, FINGERS = "/arm/wrist_ft", ["/hand/thumb/wrench", "/hand/index/wrench"]
CAMERA, JOINTS = "/scene_cam/image_raw", "/arm/joint_states"
NAMES = ["j1", "j2", "j3"]
SENSES = ["scene", "wrist", "fingers", "joints"]  # the data config's order
STRATEGIES = ["hard_vote", "soft_vote", "product_vote", "mid_fusion", "sensor_fusion"]


def _stamp(ns: int) -> dict:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


def _wrench(ns: int, force, torque=(0.0, 0.0, 0.0)) -> dict:
    xyz = ("x", "y", "z")
    return {
        "header": {"stamp": _stamp(ns), "frame_id": ""},
        "wrench": {
            "force": dict(zip(xyz, map(float, force), strict=True)),
            "torque": dict(zip(xyz, map(float, torque), strict=True)),
        },
    }


def write_dataset(out: Path) -> Path:
    """OUT/recordings/<id>/ bags, manifest.csv and the camera's boxes (scene_boxes.json)."""
    rng = np.random.default_rng(4)
    (out / "recordings").mkdir(parents=True)
    rows, images, anns = [], [], []
    for c, label in enumerate(CLASSES):
        for r in range(RECORDINGS_PER_CLASS):
            rec = f"arm_{label}_{r}"
            t0 = 1_700_000_000_000_000_000 + len(rows) * 3600 * 10**9
            with BagWriter(out / "recordings" / rec) as w:
                w.add_topic(CAMERA, "sensor_msgs/msg/Image")
                w.add_topic(WRIST, "geometry_msgs/msg/WrenchStamped")
                for topic in FINGERS:
                    w.add_topic(topic, "geometry_msgs/msg/WrenchStamped")
                w.add_topic(JOINTS, "sensor_msgs/msg/JointState")
                for i in range(SAMPLES):
                    t = t0 + i * 100_000_000
                    grey = np.clip(60 + 60 * c + rng.normal(0, 20, (SIDE, SIDE, 3)), 0, 255)
                    w.write(
                        CAMERA,
                        {
                            "header": {"stamp": _stamp(t), "frame_id": ""},
                            "height": SIDE,
                            "width": SIDE,
                            "encoding": "rgb8",
                            "is_bigendian": 0,
                            "step": 3 * SIDE,
                            "data": grey.astype(np.uint8).tobytes(),
                        },
                        t,
                    )
                    images.append(
                        {"id": len(images), "recording": rec, "stamp_ns": t}
                        | {"width": SIDE, "height": SIDE}
                    )
                    anns.append(
                        {"id": len(anns), "image_id": len(images) - 1, "bbox": [2, 2, 20, 20]}
                    )
                    w.write(
                        WRIST, _wrench(t + 3_000_000, rng.normal(c, 1, 3), rng.normal(0, 1, 3)), t
                    )
                    for k, topic in enumerate(FINGERS):
                        w.write(topic, _wrench(t + (4 + k) * 1_000_000, rng.normal(c, 1, 3)), t)
                    w.write(
                        JOINTS,
                        {
                            "header": {"stamp": _stamp(t + 7_000_000), "frame_id": ""},
                            "name": NAMES,
                            "position": rng.normal(0.5 * c, 1, 3).tolist(),
                            "velocity": [0.0] * 3,
                            "effort": rng.normal(0, 1, 3).tolist(),
                        },
                        t,
                    )
            rows.append({"recording": rec, "label": label})
    with open(out / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["recording", "label"])
        w.writeheader()
        w.writerows(rows)
    coco = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "c"}]}
    (out / "scene_boxes.json").write_text(json.dumps(coco))
    return out


def data_config(dataset: Path, cache: Path) -> dict:
    """This robot's data config: its four senses by name and type."""
    force = ["wrench.force.x", "wrench.force.y", "wrench.force.z"]
    torque = ["wrench.torque.x", "wrench.torque.y", "wrench.torque.z"]
    shipped = fillsense_config.data_config(dataset, cache)
    return shipped | {
        "modalities": SENSES,
        "class_names": CLASSES,
        "streams": {
            "scene": {
                "type": "image",
                "topic": CAMERA,
                "every_nth": 1,
                "annotations": "scene_boxes.json",
            },
            "wrist": {"type": "vector", "sources": [{"topic": WRIST, "fields": force + torque}]},
            "fingers": {
                "type": "vector",
                "sources": [{"topic": t, "fields": force} for t in FINGERS],
            },
            "joints": {
                "type": "vector",
                "sources": [{"topic": JOINTS, "names": NAMES, "fields": ["position", "effort"]}],
            },
        },
        "held": shipped["held"] | {"method": "none", "modality": "fingers"},
        "sync": {"lead": None, "slop_ms": 20.0, "window_ms": 0.0},
        "preprocess": shipped["preprocess"] | {"image_size": 16},
        "split": {
            "method": "sample",
            "val_fraction": 0.25,
            "group": None,
            "folds": None,
            "fold": 0,
        },
        "seed": "${oc.select:seed,0}",
        "device_cache_accelerator": "${oc.select:trainer.accelerator,cpu}",
        "ingest_workers": 1,
    }


@pytest.fixture(scope="module")
def arm(tmp_path_factory) -> dict:
    """The dataset, its data config in a Hydra search path (``data=arm``), the cache built."""
    root = tmp_path_factory.mktemp("arm")
    dataset = write_dataset(root / "dataset")
    data = data_config(dataset, root / "cache")
    (root / "conf" / "data").mkdir(parents=True)
    (root / "conf" / "data" / "arm.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    cache = ingest(ingest_settings(parse_data_config({**data, "seed": 0})), progress=False)
    return {"root": root, "dataset": dataset, "cache": cache, "data": data}


def train_config(arm: dict, strategy: str, extra: list[str] | None = None):
    return searched_data_config(
        arm["root"] / "conf",
        "arm",
        arm["root"] / "store",
        strategy,
        [
            "unimodal=paper",  # fixed epochs, no inner split of the few lifts
            "unimodal.image.epochs=1",
            "unimodal.vector.epochs=2",
            *(["strategy.epochs=2"] if strategy in ("mid_fusion", "sensor_fusion") else []),
            # in-sample stacking: no fold nets to train (cross_fit is tested on the tiny data)
            *(["stacking=in_sample"] if strategy == "mid_fusion" else []),
            *(extra or []),
        ],
    )


def test_the_senses_are_the_data_configs(arm):
    cfg = parse_data_config({**arm["data"], "seed": 0})
    assert cfg.modalities == tuple(SENSES) and cfg.images == ("scene",)
    assert [cfg.sense_type(m) for m in SENSES] == ["image", "vector", "vector", "vector"]
    meta = json.loads((arm["cache"] / "meta.json").read_text())
    assert meta["modalities"] == SENSES
    assert meta["dims"] == {"scene": [16, 16, 3], "wrist": [6], "fingers": [6], "joints": [6]}
    assert meta["settings"]["images"] == {"scene": {"topic": CAMERA, "every_nth": 1}}
    assert np.load(arm["cache"] / "scene.npy").dtype == np.uint8
    assert np.load(arm["cache"] / "fingers.npy").dtype == np.float32
    assert meta["samples"] == len(CLASSES) * RECORDINGS_PER_CLASS * SAMPLES  # all matched
    with open(arm["cache"] / "index.csv") as f:
        assert next(csv.reader(f))[5:] == [f"stamp_{m}" for m in SENSES]
    # the camera leads by default; a vector sense may lead instead, the camera its partner
    s = ingest_settings(parse_data_config({**arm["data"], "seed": 0}))
    assert s.lead == "scene"
    from fillsense.ingest.annotations import Boxes
    from fillsense.ingest.recording import ingest_recording

    rec = arm["dataset"] / "recordings" / "arm_half_1"
    boxes = {"scene": Boxes.load(arm["dataset"] / "scene_boxes.json")}
    led = parse_data_config(
        {**arm["data"], "seed": 0, "sync": arm["data"]["sync"] | {"lead": "joints"}}
    )
    by_joints, _ = ingest_recording(rec, "arm_half_1", None, boxes, ingest_settings(led))
    by_camera, _ = ingest_recording(rec, "arm_half_1", None, boxes, s)
    assert (by_joints["stamp_scene"] == by_camera["stamp_scene"]).all()
    assert (by_joints["lead_ns"] == by_joints["stamp_joints"]).all()
    assert np.array_equal(by_joints["scene"], by_camera["scene"])


def test_a_sense_without_a_recipe_of_its_own_gets_its_types(arm):
    from fillsense.strategies.recipes import recipe_key

    cfg = train_config(arm, "soft_vote", ["+unimodal.joints={epochs: 3}"])
    assert recipe_key(cfg.unimodal, "scene", "image") == "image"
    assert recipe_key(cfg.unimodal, "wrist", "vector") == "vector"
    assert recipe_key(cfg.unimodal, "joints", "vector") == "joints"
    assert recipe_key(cfg.unimodal, "tactile", "vector") == "tactile"  # the paper's own


def test_a_misnamed_sense_is_refused(arm):
    with pytest.raises(DataConfigError, match=r"data.streams.wrist.type must be one of"):
        streams = arm["data"]["streams"] | {
            "wrist": arm["data"]["streams"]["wrist"] | {"type": "ft"}
        }
        parse_data_config({**arm["data"], "streams": streams})


def two_cameras(arm: dict) -> dict:
    """The arm's data config with its camera read a second time, at half the rate, as another
    image sense (``overview``)."""
    overview = {"type": "image", "topic": CAMERA, "every_nth": 2, "annotations": "scene_boxes.json"}
    data = {**arm["data"], "seed": 0, "streams": arm["data"]["streams"] | {"overview": overview}}
    return data | {"modalities": [*SENSES, "overview"]}


def test_two_cameras_are_two_image_senses_with_a_conv_arm_each(arm):
    import torch

    from fillsense.ingest.annotations import Boxes
    from fillsense.ingest.recording import ingest_recording
    from fillsense.nets import build_sensor_fusion

    # the camera read a second time as another sense, at half the rate: its used frames are
    # matched to the lead camera's like any other stream's samples
    cfg = parse_data_config(two_cameras(arm))
    assert cfg.images == ("scene", "overview")
    s = ingest_settings(cfg)
    assert s.lead == "scene" and set(s.fingerprint()["images"]) == {"scene", "overview"}
    boxes = Boxes.load(arm["dataset"] / "scene_boxes.json")
    arrays, stats = ingest_recording(
        arm["dataset"] / "recordings" / "arm_empty_2",
        "arm_empty_2",
        None,
        {"scene": boxes, "overview": boxes},
        s,
    )
    assert len(arrays["lead_ns"]) == SAMPLES // 2 == stats["kept"]  # every other frame
    assert (arrays["stamp_overview"] == arrays["stamp_scene"]).all()
    assert np.array_equal(arrays["overview"], arrays["scene"])

    dims = {"scene": (16, 16, 3), "overview": (16, 16, 3), "wrist": (6,), "joints": (6,)}
    net = build_sensor_fusion(
        dims=dims,
        images=["scene", "overview"],
        num_classes=3,
        conv_blocks=2,
        channels=4,
        conv_dense=100,
        arm=[100, 100, 100, 100],
        join=100,
        head=[100, 100, 100],
    )
    assert list(net.conv) == ["overview", "scene"] and net.dense_inputs == ["joints", "wrist"]
    batch = {m: torch.zeros(5, 3, 16, 16) for m in ("scene", "overview")}
    batch |= {m: torch.zeros(5, 6) for m in ("wrist", "joints")}
    assert net(batch).shape == (5, 3)
    # an arm of its own per vector sense: each reads only its sense
    dims["joints"] = (9,)
    keywords = dict(
        images=["scene", "overview"], num_classes=3, conv_blocks=2, channels=4, conv_dense=100
    )
    keywords |= dict(arm=[100, 100, 100, 100], join=100, head=[100, 100, 100])
    own = build_sensor_fusion(dims=dims, dense_arms="per_sense", **keywords)
    assert own.dense is None and list(own.arms) == ["joints", "wrist"]
    assert [own.arms[m][0].in_features for m in own.arms] == [9, 6]
    assert own.head[0][0].in_features == 4 * 100  # two conv arms, two dense arms
    batch["joints"] = torch.zeros(5, 9)
    assert own(batch).shape == (5, 3)
    with pytest.raises(ValueError, match=r"dense_arms must be one of \('joint', 'per_sense'\)"):
        build_sensor_fusion(dims=dims, dense_arms="both", **keywords)


def test_the_ablation_sweeps_every_subset_of_the_datas_senses(arm):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from fillsense.utils.compose import sense_subsets
    from fillsense.utils.paths import CONF_DIR

    assert sense_subsets(["vision", "tactile", "proprio"]) == (
        "[vision,tactile],[vision,proprio],[tactile,proprio],[vision,tactile,proprio]"
    )
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "train",
            [
                f"hydra.searchpath=[file://{arm['root'] / 'conf'}]",
                "data=arm",
                "experiment=ablation",
            ],
            return_hydra_config=True,
        )
    subsets = OmegaConf.to_container(cfg.hydra.sweeper.params, resolve=True)["modalities"]
    assert subsets.startswith("[scene,wrist],[scene,fingers],")
    assert subsets.count("[") == 11 and subsets.endswith(",[scene,wrist,fingers,joints]")


@pytest.mark.slow
def test_four_senses_through_every_strategy_predict_robustness_and_the_report(arm, tmp_path):
    import torch

    from fillsense.apps.predict import predict
    from fillsense.apps.report import main as report
    from fillsense.apps.robustness import main as robustness
    from fillsense.apps.train import run
    from fillsense.rundir.load import load_run
    from fillsense.strategies.errors import StrategyError

    sweep = tmp_path / "sweep"
    for m in SENSES:  # any one sense alone
        metrics = run(train_config(arm, "unimodal", [f"modalities=[{m}]"]), sweep / f"uni_{m}")
        assert metrics["modalities"] == [m] and metrics["n_val"] > 0
    with pytest.raises(StrategyError, match=r"uses one modality.*modalities=\[<sense>\]"):
        run(train_config(arm, "unimodal"), tmp_path / "none")
    for s in STRATEGIES:  # the fusions fuse every sense of the data by default
        metrics = run(train_config(arm, s), sweep / s)
        assert metrics["strategy"] == s and metrics["modalities"] == sorted(SENSES)
        assert set(metrics["modality_calibration"] or {}) <= set(SENSES)
    run(train_config(arm, "soft_vote", ["modalities=[wrist,fingers]"]), sweep / "soft_pair")

    # sensor fusion: a conv arm for the camera, one dense arm over the three vector senses
    fusion = load_run(sweep / "sensor_fusion")
    net = fusion.module.model.net
    assert list(net.conv) == ["scene"] and net.dense_inputs == ["fingers", "joints", "wrist"]
    assert net.dense[0].in_features == 18
    state = torch.load(sweep / "sensor_fusion" / "checkpoints" / "final.pt", weights_only=True)
    assert any(k.startswith("model.net.conv.scene.") for k in state)

    # predict: a recording through each run's own ingestion, the camera's boxes given
    recording = arm["dataset"] / "recordings" / "arm_full_0"
    for name in ("sensor_fusion", "mid_fusion", "uni_scene"):
        (result,) = predict(
            load_run(sweep / name), [recording], {"scene": arm["dataset"] / "scene_boxes.json"}
        )
        assert result["samples"] == SAMPLES
        assert result["verdict"]["log_prob"]["class"] in CLASSES

    # robustness: the image corruptions apply to the camera only
    assert robustness([str(sweep / "sensor_fusion"), "--out", str(tmp_path / "robust")]) == 0
    with open(tmp_path / "robust" / "robustness.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["corrupted"] for r in rows} == set(SENSES)
    assert {r["corrupted"] for r in rows if r["corruption"] == "blur"} == {"scene"}

    # the report: a row per strategy and senses, no paper number for these senses
    assert report([str(sweep)]) == 0
    with open(sweep / "table.csv") as f:
        table = list(csv.DictReader(f))
    assert {(r["strategy"], r["modalities"]) for r in table} >= {
        ("unimodal", "joints"),
        ("unimodal", "scene"),
        ("sensor_fusion", "+".join(sorted(SENSES))),
        ("soft_vote", "fingers+wrist"),
    }
    assert all(not r["paper_mean"] for r in table)


def test_a_cameras_normalisation_is_its_own_and_in_its_nets_store_key(arm, monkeypatch):
    """A camera's statistics come from a draw of its own (a seed from its name and the run
    seed), not from a generator shared in the order the cameras load; and they are part of
    its net's store key, so a net never meets inputs normalised otherwise than in training."""
    from fillsense.data import datamodule
    from fillsense.data.datamodule import FillDataModule
    from fillsense.strategies.store import store_key
    from fillsense.strategies.unimodal_training import UnimodalTraining

    monkeypatch.setattr(datamodule, "NORM_IMAGES", 40)  # a draw of some training images
    data = parse_data_config(two_cameras(arm))

    def setup(load: list[str]) -> FillDataModule:
        dm = FillDataModule(data, load=load)
        dm.setup("fit")
        return dm

    alone, both = setup(["overview"]), setup(["scene", "overview"])
    assert len(both.train_rows) > 40  # a draw, not every training image
    for a, b in zip(alone.norm["overview"], both.norm["overview"], strict=True):
        assert np.array_equal(a, b)  # the same draw whatever else loads
    assert not np.array_equal(both.norm["scene"][0], both.norm["overview"][0])  # each its own
    cfg = train_config(arm, "unimodal")

    def key(dm: FillDataModule) -> str:
        training = UnimodalTraining(cfg, dm, None, "overview")
        return store_key(training._keyed(training.material(dm.train_rows, None)))

    assert key(alone) == key(both)
    mean, std = both.norm["overview"]
    both.norm["overview"] = (mean + np.float32(0.01), std)
    assert key(both) != key(alone)

"""Exported strategies (``python -m fillsense.export``) give what the torch path gives: every
shipped kind, ONNX through onnxruntime and TorchScript through torch.jit, on the run's own
validation samples. Tolerance 1e-5 on probabilities in [0, 1]: the export computes the same
float32 operations, but onnxruntime's kernels (convolutions, GEMM, fused softmax) order
their sums differently, which moves a probability by a few float32 ulps (about 1e-7 here)
per layer; 1e-5 leaves room for the deepest path (the temporal GRU over a lift) while
catching any real difference (a lost temperature or normalisation moves them by > 1e-2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_cli, stream_verdicts, train_config
from fillsense.apps.export import main
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.data.datamodule import to_batch
from fillsense.deploy import FORMATS, SIDECAR, ExportedModel, ExportError, export_run
from fillsense.deploy.inputs import InputsError
from fillsense.rundir.load import load_run

TOLERANCE = 1e-5
SHRINK = ["strategy.epochs=1"]
# (name, strategy, overrides): every shipped kind and stacking variant
KINDS = [
    ("vision", "vision", []),
    ("tactile", "tactile", []),
    ("proprio", "proprio", []),
    ("hard_vote", "hard_vote", []),
    ("soft_vote", "soft_vote", []),
    ("product_vote", "product_vote", []),
    ("mid_in_sample", "mid_fusion", ["stacking=in_sample"]),
    ("mid_cross_fit", "mid_fusion", []),
    ("mid_fold_mean", "mid_fusion", ["stacking.evaluate_with=fold_mean"]),
    ("sensor_fusion", "sensor_fusion", []),
    # the tiny data's one training lift per class leaves its weights nothing to be fit on:
    # the product vote's (strategies/ensemble.py), through the ensemble's own path
    ("ensemble", "ensemble", []),
    ("temporal", "temporal", []),
    ("temporal_mid", "temporal_mid", []),
]
SEQUENTIAL = ("temporal", "temporal_mid")


@pytest.fixture(scope="module")
def runs(tiny_cache_cfg, tmp_path_factory) -> dict[str, Path]:
    """One tiny run of each kind, lifts held out, sharing one store (one set of nets)."""
    d = tmp_path_factory.mktemp("export")
    out = {}
    for name, strategy, extra in KINDS:
        cfg = train_config(tiny_cache_cfg, d / "store", strategy, extra)
        run(cfg, d / name)
        out[name] = d / name
    return out


def _validation(run_dir: Path):
    """The run, its validation samples' cache values, and its validation lifts (cache rows in
    time order, positions into those values)."""
    trained = load_run(run_dir)
    dm = build_datamodule(trained.cfg.data, load=trained.modalities, device_cache="off")
    dm.setup("validate")
    rows = np.sort(dm.val_rows)
    values = {m: np.asarray(dm.arrays[m][rows]) for m in trained.modalities}
    position = {int(r): i for i, r in enumerate(rows)}
    lifts = [np.array([position[int(r)] for r in lift]) for lift in dm.lifts(rows)]
    return trained, values, lifts


def _images(trained) -> list[str]:
    return [m for m in trained.modalities if len(trained.info["dims"][m]) == 3]


def _compare(trained, values: dict, lifts: list, exported: ExportedModel) -> None:
    n = len(next(iter(values.values())))
    # half the samples with their first sense failed: the masked path is exported too
    present = {trained.modalities[0]: np.arange(n) % 2 == 0} if len(trained.modalities) > 1 else {}
    masks = {m: torch.from_numpy(p) for m, p in present.items()}
    batch = to_batch(values, trained.norm, _images(trained))
    batch |= {f"present/{m}": p for m, p in masks.items()}
    with torch.no_grad():
        if not exported.sequential:
            want = trained.module.evaluate(batch)
            scores, pred = exported(values, present)
            np.testing.assert_allclose(scores, want.scores.numpy(), rtol=0, atol=TOLERANCE)
            sure = np.sort(want.scores.numpy(), 1)
            sure = sure[:, -1] - sure[:, -2] > 2 * TOLERANCE  # an argmax a rounding cannot flip
            assert (pred[sure] == want.pred.numpy()[sure]).all()
            return
        for lift in lifts:  # the step, sample by sample, against the whole lift at once
            part = {k: v[lift] for k, v in batch.items()}
            want = trained.module.evaluate(part).scores.numpy()
            state, got = exported.initial_state(1), []
            for i in lift:
                step = {m: values[m][i : i + 1] for m in values}
                mask = {m: p[i : i + 1] for m, p in present.items()}
                scores, _, state = exported.step(step, state, mask)
                got.append(scores[0])
            np.testing.assert_allclose(np.stack(got), want, rtol=0, atol=TOLERANCE)


@pytest.mark.slow
@pytest.mark.parametrize("name", [k[0] for k in KINDS])
def test_onnx_and_torchscript_give_the_torch_path(runs, name, tmp_path):
    trained, values, lifts = _validation(runs[name])
    for fmt in ("onnx", "torchscript"):
        sidecar = export_run(trained, fmt, tmp_path / fmt)
        # one file and its sidecar: ONNX's weights inside, no external data file beside
        assert sorted(p.name for p in (tmp_path / fmt).iterdir()) == sorted([FORMATS[fmt], SIDECAR])
        meta = json.loads(sidecar.read_text())
        assert meta["class_names"] == trained.class_names
        assert [s["name"] for s in meta["senses"]] == trained.modalities
        assert meta["run"]["key"] and meta["run"]["strategy"] == trained.info["strategy"]
        assert meta["data"]["held"]["method"] and meta["data"]["preprocess"]["image_size"]
        assert meta["sequential"] == (name in SEQUENTIAL)
        _compare(trained, values, lifts, ExportedModel(tmp_path / fmt))


@pytest.mark.slow
def test_the_export_command_and_its_errors(runs, tmp_path, capsys):
    out = tmp_path / "ts"
    proc = run_cli(
        "fillsense.export", str(runs["soft_vote"]), "--format", "torchscript", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "model.pt").exists() and (out / "model.json").exists()
    meta = json.loads((out / "model.json").read_text())
    senses = [s["name"] for s in meta["senses"]]
    assert meta["inputs"] == [*senses, *(f"present_{m}" for m in senses)]
    assert main([str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "nothing: no such directory" in capsys.readouterr().err
    exported = ExportedModel(out)
    with pytest.raises(ExportError, match="missing"):
        exported({})
    with pytest.raises(ExportError, match="no model.json"):
        ExportedModel(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("name", [k[0] for k in KINDS])
def test_the_stream_gives_what_causal_ingestion_and_the_torch_path_give(runs, name, tiny_dataset):
    """The live classifier, fed a validation recording message by message and deciding each
    sample as early as it can, gives the samples that ingestion under the causal rules gives
    with the whole recording known (``data.causal``), and the torch path's scores on them."""
    from fillsense.deploy.stream import LiftClassifier
    from fillsense.ingest.recording import ingest_recording

    trained = load_run(runs[name])
    rec = json.loads((runs[name] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    clf = LiftClassifier.from_run(trained, boxes=tiny_dataset / "annotations.json")
    verdicts = stream_verdicts(clf, bag, rec)
    offline, stats = ingest_recording(bag, rec, None, clf.boxes, clf.settings)
    assert [v.stamp_ns for v in verdicts] == offline["lead_ns"].tolist()
    assert stats["dropped"] == dict(clf.dropped)
    batch = to_batch({m: offline[m] for m in trained.modalities}, trained.norm, _images(trained))
    with torch.no_grad():
        want = trained.module.evaluate(batch).scores.numpy()  # a sequential kind: the lift
    got = np.stack([v.scores for v in verdicts])
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)
    assert [v.samples for v in verdicts] == list(range(1, len(verdicts) + 1))
    last = verdicts[-1]
    assert last.rule == ("own" if name in SEQUENTIAL else "majority")
    if trained.strategy.scores_are_probabilities:  # a hard vote's vote shares: no log-prob
        summed = np.log(np.maximum(want, 1e-12)).sum(0)
        assert last.log_prob == trained.class_names[int(summed.argmax())]
    else:
        assert last.log_prob is None


@pytest.mark.slow
def test_the_stream_runs_from_an_export_and_replays_a_bag(runs, tiny_dataset, tmp_path):
    from fillsense.deploy.stream import LiftClassifier

    rec = json.loads((runs["sensor_fusion"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    boxes = tiny_dataset / "annotations.json"
    export_run(load_run(runs["sensor_fusion"]), "onnx", tmp_path / "onnx")
    from_export = stream_verdicts(LiftClassifier.from_export(tmp_path / "onnx", boxes), bag, rec)
    from_run = stream_verdicts(LiftClassifier.from_run(runs["sensor_fusion"], boxes), bag, rec)
    assert [v.stamp_ns for v in from_export] == [v.stamp_ns for v in from_run]
    np.testing.assert_allclose(
        np.stack([v.scores for v in from_export]),
        np.stack([v.scores for v in from_run]),
        rtol=0,
        atol=TOLERANCE,
    )
    out = tmp_path / "timeline.csv"
    proc = run_cli(
        "fillsense.stream",
        str(tmp_path / "onnx"),
        str(bag),
        "--annotations",
        str(boxes),
        "--output",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "final: " in proc.stdout
    rows = out.read_text().splitlines()
    assert len(rows) == 1 + len(from_run) and rows[0].startswith("stamp_ns,samples,verdict")
    with pytest.raises(InputsError, match="fixed_box"):
        LiftClassifier.from_run(runs["sensor_fusion"])  # a camera with no box


def test_the_causal_rules_are_an_option_with_their_own_cache_key(tiny_dataset, tmp_path):
    from conftest import data_config
    from fillsense.ingest import DataConfigError, ingest_settings, parse_data_config
    from fillsense.ingest.cache import cache_key

    offline = data_config(tiny_dataset, tmp_path, [])
    causal = data_config(tiny_dataset, tmp_path, ["data.causal=true"])
    s_off, s_on = (ingest_settings(parse_data_config(c)) for c in (offline, causal))
    # the offline rules keep the keys of caches built before the option existed
    assert "causal" not in s_off.fingerprint() and s_on.fingerprint()["causal"] is True
    assert cache_key(s_off) != cache_key(s_on)
    older = {k: v for k, v in offline.items() if k != "causal"}  # a run's config from before
    assert parse_data_config(older).causal is False
    with pytest.raises(DataConfigError, match="window_ms"):
        ingest_settings(
            parse_data_config(
                data_config(tiny_dataset, tmp_path, ["data.causal=true", "data.sync.window_ms=10"])
            )
        )


def _stand_in_ros(monkeypatch, bag: Path, published: list) -> None:
    """rclpy, std_msgs and rosidl_runtime_py as far as examples/ros2_node.py uses them: spin
    delivers the bag's messages, in the bag's order, to the node's subscriptions."""
    import sys
    import types

    from fillsense.bags.reader import Bag

    subscriptions: dict = {}

    class Node:
        def __init__(self, name):
            self.name = name

        def create_publisher(self, kind, topic, depth):
            return types.SimpleNamespace(publish=lambda msg: published.append(msg.data))

        def create_subscription(self, kind, topic, callback, depth):
            subscriptions[topic] = callback

        def destroy_node(self):
            pass

    def spin(node):
        for topic, _, _, msg in Bag(bag).messages(list(subscriptions)):
            subscriptions[topic](msg)

    rclpy = types.ModuleType("rclpy")
    rclpy.init, rclpy.spin, rclpy.shutdown = (lambda: None), spin, (lambda: None)
    node_module = types.ModuleType("rclpy.node")
    node_module.Node = Node
    std_msgs, std_msg = types.ModuleType("std_msgs"), types.ModuleType("std_msgs.msg")
    std_msg.String = lambda data: types.SimpleNamespace(data=data)
    rosidl, utilities = types.ModuleType("rosidl_runtime_py"), types.ModuleType("utilities")
    utilities.get_message = lambda name: name
    for name, module in {
        "rclpy": rclpy,
        "rclpy.node": node_module,
        "std_msgs": std_msgs,
        "std_msgs.msg": std_msg,
        "rosidl_runtime_py": rosidl,
        "rosidl_runtime_py.utilities": utilities,
    }.items():
        monkeypatch.setitem(sys.modules, name, module)


@pytest.mark.slow
def test_the_ros2_node_publishes_the_streams_verdicts(runs, tiny_dataset, tmp_path, monkeypatch):
    import runpy

    from fillsense.deploy.stream import LiftClassifier

    rec = json.loads((runs["mid_cross_fit"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    boxes = tiny_dataset / "annotations.json"
    export_run(load_run(runs["mid_cross_fit"]), "torchscript", tmp_path / "ts")
    published: list = []
    _stand_in_ros(monkeypatch, bag, published)
    node = runpy.run_path(str(Path(__file__).parents[1] / "examples" / "ros2_node.py"))
    clf = LiftClassifier.from_export(tmp_path / "ts", boxes)
    types = [f"--type={t}=pkg/msg/T" for t in clf.topics]
    node["main"]([str(tmp_path / "ts"), *types, "--annotations", str(boxes), "--recording", rec])
    want = stream_verdicts(clf, bag, rec)
    got = [json.loads(p) for p in published]
    assert [g["stamp_ns"] for g in got] == [v.stamp_ns for v in want]
    assert [g["verdict"] for g in got] == [v.label for v in want]
    assert (
        len((Path(__file__).parents[1] / "examples" / "ros2_node.py").read_text().splitlines())
        <= 90
    )

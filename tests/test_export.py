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

from conftest import run_main, stream_verdicts, train_config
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
    proc = run_main(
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
    proc = run_main(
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
    with pytest.raises(InputsError, match="--fixed-box"):
        LiftClassifier.from_run(runs["sensor_fusion"])  # a camera with no box


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sensor_fusion", "temporal"])  # majority and own verdicts
def test_the_stream_writes_an_mcap_to_watch(runs, name, tiny_dataset, tmp_path, capsys):
    """``python -m fillsense.stream RUN BAG --output CSV --output-mcap OUT.mcap`` (its main, in
    this process): the file holds the bag's camera and one crop and verdict per CSV row, and
    its verdicts are the CSV's numbers, digit for digit (one computation, two writers);
    tests/test_watch.py reads the rest of the file back."""
    import csv

    from fillsense.apps.stream import main as stream
    from fillsense.bags.reader import Bag
    from fillsense.deploy.watch import CROP, PREDICTION, VERDICT, VERDICT_CLASS

    rec = json.loads((runs[name] / "split.json").read_text())["val_recordings"][0]
    bag, boxes = tiny_dataset / "recordings" / rec, tiny_dataset / "annotations.json"
    timeline, out = tmp_path / "timeline.csv", tmp_path / "watch.mcap"
    given = [str(runs[name]), str(bag), "--annotations", str(boxes)]
    assert stream([*given, "--output", str(timeline), "--output-mcap", str(out)]) == 0
    assert f"written: {out}" in capsys.readouterr().out
    with open(timeline) as f:
        rows = list(csv.DictReader(f))
    names, watched = load_run(runs[name]).class_names, Bag(out)
    camera = next(t for t in watched.topics if not t.startswith("/fillsense/"))
    assert {t: i.count for t, i in watched.topics.items()} == {
        camera: Bag(bag).topics[camera].count,
        **{t: len(rows) for t in (CROP, VERDICT, VERDICT_CLASS, PREDICTION)},
    }
    read = [[m for *_, m in watched.messages([t])] for t in (VERDICT, VERDICT_CLASS, PREDICTION)]
    six = lambda r: f"{r.score:.6f}"  # noqa: E731 - the CSV's digits
    for row, verdict, decided, prediction in zip(rows, *read, strict=True):
        stamp = verdict.header.stamp.sec * 10**9 + verdict.header.stamp.nanosec
        assert stamp == int(row["stamp_ns"])
        assert [six(r) for r in prediction.results] == [row[f"prob_{c}"] for c in names]
        if row["verdict"] == "undecided":
            assert decided.results == []
            continue
        assert [(r.class_id, six(r)) for r in decided.results] == [
            (row["verdict"], row["probability"])
        ]
        assert six(verdict.results[names.index(row["verdict"])]) == row["probability"]
        if name in SEQUENTIAL:  # its own verdict: the step's scores
            assert [r.score for r in verdict.results] == [r.score for r in prediction.results]
    # a replay that gives no sample (no box for any frame) writes nothing, not even scratch
    none = tmp_path / "none.json"
    none.write_text(json.dumps({"images": [], "annotations": [], "categories": []}))
    nothing = tmp_path / "nothing.mcap"
    assert stream([*given[:2], "--annotations", str(none), "--output-mcap", str(nothing)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none.json", "timeline.csv", "watch.mcap"]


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


NODE = Path(__file__).parents[1] / "examples" / "ros2_node.py"
JOINTS = "/right/open_manipulator_p/joint_states"
FINGERTIPS = "/right/AllSensors"


def _node(monkeypatch, bag: Path, argv: list[str]):
    """examples/ros2_node.py run as ``argv`` under the stand-in rclpy (tests/ros2_stand_in.py)
    fed ``bag``: the stand-in, with what the node published."""
    import runpy

    from ros2_stand_in import StandIn

    stand_in = StandIn(bag).install(monkeypatch)
    runpy.run_path(str(NODE))["main"](argv)
    return stand_in


def _round_trips(stand_in, folder: Path) -> None:
    """Every message the node published, CDR-encoded by the bags' writer and decoded by
    their reader, is what it published."""
    from ros2_stand_in import round_trip, to_plain

    assert stand_in.published
    back = round_trip(stand_in.published, folder)
    assert back == [to_plain(m) for _, m in stand_in.published]


@pytest.mark.slow
def test_the_ros2_node_publishes_typed_verdicts(runs, tiny_dataset, tmp_path, monkeypatch):
    """vision_msgs/msg/Classification: the sample's stamp, the classes in the model's order,
    each with its mean probability over the lift so far; the sensor topics best effort, the
    verdict reliable, every message type the bag's own."""
    from fillsense.deploy.stream import LiftClassifier
    from ros2_stand_in import HistoryPolicy, ReliabilityPolicy

    rec = json.loads((runs["mid_cross_fit"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    boxes = tiny_dataset / "annotations.json"
    export_run(load_run(runs["mid_cross_fit"]), "torchscript", tmp_path / "ts")
    args = [f"model:={tmp_path / 'ts'}", "box_source:=annotations", f"annotations:={boxes}"]
    argv = ["ros2_node.py", "--ros-args", *(w for a in args for w in ("-p", a))]
    argv += ["-p", f"recording:={rec}", "-r", "/fillsense/verdict:=/robot/verdict"]
    stand_in = _node(monkeypatch, bag, argv)
    clf = LiftClassifier.from_export(tmp_path / "ts", boxes)
    want = stream_verdicts(clf, bag, rec)
    got = [m for topic, m in stand_in.published if topic == "/robot/verdict"]
    assert len(got) == len(stand_in.published) == len(want) > 0
    kind, qos = stand_in.publishers["/robot/verdict"]
    assert kind._type == "vision_msgs/msg/Classification"
    assert (qos.reliability, qos.history, qos.depth) == (
        ReliabilityPolicy.RELIABLE, HistoryPolicy.KEEP_LAST, 10
    )  # fmt: skip
    assert sorted(stand_in.subscriptions) == sorted(clf.topics)
    for _, _, sensor_qos in stand_in.subscriptions.values():
        assert (sensor_qos.reliability, sensor_qos.depth) == (ReliabilityPolicy.BEST_EFFORT, 10)
    for i, (msg, v) in enumerate(zip(got, want, strict=True)):
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(v.stamp_ns, 10**9)
        assert [r.class_id for r in msg.results] == clf.class_names
        # the lift's mean probability of each class so far: float64 sums of at most a few
        # dozen float32 probabilities, in another order, differ by far under 1e-9
        mean = np.mean(np.array([w.scores for w in want[: i + 1]], np.float64), axis=0)
        np.testing.assert_allclose([r.score for r in msg.results], mean, rtol=0, atol=1e-9)
    assert any("lift over" in text for _, text in stand_in.logged)
    _round_trips(stand_in, tmp_path / "round_trip")
    assert len(NODE.read_text().splitlines()) <= 150  # was 90 with argv flags and JSON alone;
    # its settings as declared ROS parameters, their checks, QoS and the typed message take
    # the rest: still an adapter, the classifier is LiftClassifier


def _readme_node_commands() -> list[list[str]]:
    """The README's commands of its ROS 2 node block, as words."""
    import shlex

    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = text[text.index("## On the robot") :].split("```bash\n", 1)[1].split("```")[0]
    return [shlex.split(line) for line in block.replace("\\\n", " ").splitlines() if line]


@pytest.mark.slow
def test_the_readmes_node_command_runs_on_the_demo_export(
    runs, tiny_dataset, tmp_path, monkeypatch
):
    """The README's export and node commands as written, with the demo's sweep and export
    folders standing for the tiny data's; then the same node on the run folder itself (its
    message types from its dataset's bags), as JSON, and on the node's clock (a replay
    under use_sim_time) where the data's time base is the log's."""
    from fillsense.deploy.stream import LiftClassifier

    rec = json.loads((runs["tactile"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    folders = {"outputs/sweeps/demo": str(runs["tactile"]), "outputs/export/": f"{tmp_path}/"}
    export, node = _readme_node_commands()
    assert export[:3] == ["python", "-m", "fillsense.export"] and node[1] == "examples/ros2_node.py"
    for words in (export, node):
        for i in range(len(words)):
            for demo, here in folders.items():
                words[i] = words[i].replace(demo, here)
    assert main(export[3:]) == 0  # python -m fillsense.export
    stand_in = _node(monkeypatch, bag, node[1:])
    ts = tmp_path / "tactile"
    assert stand_in.declared["model"] == str(ts)
    sidecar = json.loads((ts / "model.json").read_text())
    assert sidecar["message_types"][FINGERTIPS] == "sensor_pkg/msg/AllSensors"
    want = stream_verdicts(LiftClassifier.from_export(ts), bag, rec)
    got = [m for _, m in stand_in.published]
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in got] == [
        divmod(v.stamp_ns, 10**9) for v in want
    ]
    argv = ["ros2_node.py", "--ros-args", "-p", f"model:={runs['tactile']}"]
    as_json = _node(monkeypatch, bag, [*argv, "-p", "verdict_format:=json"])
    verdicts = [json.loads(m.data) for _, m in as_json.published]
    assert [(v["stamp_ns"], v["verdict"]) for v in verdicts] == [
        (v.stamp_ns, v.label) for v in want
    ]
    _round_trips(as_json, tmp_path / "round_trip")
    # the data's time base the log's: the stamps are the node's clock's, which under
    # use_sim_time is the replay's /clock (the stand-in's: each message's log time)
    sidecar["data"]["time_base"] = "log"
    (ts / "model.json").write_text(json.dumps(sidecar))
    clocked = _node(monkeypatch, bag, [*node[1:], "-p", "use_sim_time:=true"])
    logged = stream_verdicts(LiftClassifier.from_export(ts), bag, rec)
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in clocked.published] == [
        v.stamp_ns for v in logged
    ]
    assert [v.stamp_ns for v in logged] != [v.stamp_ns for v in want]


def _fed(classifier, bag: Path, recording: str, silent: str, after_ns: int) -> list:
    """``stream_verdicts`` with ``silent`` giving nothing after ``after_ns``: (verdict,
    whether it came before the end of the bag)."""
    from fillsense.bags.reader import Bag

    classifier.reset(recording)
    out = []
    lazy = list(classifier.engine.cameras)
    for topic, t, _, msg in Bag(bag).messages(classifier.topics, "header", lazy=lazy):
        if topic != silent or t <= after_ns:
            out += [(v, True) for v in classifier.feed(topic, t, msg)]
    return out + [(v, False) for v in classifier.finish()]


@pytest.mark.slow
def test_a_silent_topic_is_classified_without_its_sense_or_dropped(runs, tiny_dataset):
    """The joints go silent mid-lift: the soft vote classifies the samples that waited for
    them, live, from the camera and the fingertips alone, as the torch path does with the
    joints missing; the tactile net alone cannot answer without the fingertips, so when they
    go silent their samples are dropped and counted."""
    from fillsense.deploy.stream import LiftClassifier
    from fillsense.formats.batch_keys import present_key
    from fillsense.ingest.recording import ingest_recording

    trained = load_run(runs["soft_vote"])
    rec = json.loads((runs["soft_vote"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    clf = LiftClassifier.from_run(trained, tiny_dataset / "annotations.json")
    # the samples of the whole recording (the stream's: test_the_stream_gives_what_...)
    offline = ingest_recording(bag, rec, None, clf.boxes, clf.settings)[0]
    cut = int(offline["lead_ns"][len(offline["lead_ns"]) // 2])
    fed = _fed(clf, bag, rec, JOINTS, cut)
    assert [v.stamp_ns for v, _ in fed] == offline["lead_ns"].tolist()
    assert clf.silences == {JOINTS: 1}
    rows = [i for i, (v, _) in enumerate(fed) if v.missing]
    assert rows and all(fed[i][0].missing == ("proprio",) and fed[i][1] for i in rows)
    batch = to_batch(
        {m: offline[m][rows] for m in trained.modalities}, trained.norm, _images(trained)
    )
    with torch.no_grad():
        every = trained.module.evaluate(batch).scores.numpy()
        batch[present_key("proprio")] = torch.zeros(len(rows), dtype=torch.bool)
        want = trained.module.evaluate(batch).scores.numpy()
    got = np.stack([fed[i][0].scores for i in rows])
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)
    assert not np.allclose(got, every, atol=1e-3)  # the joints' vote is gone

    tactile = LiftClassifier.from_run(runs["tactile"], timeout_s=0.5)
    rec = json.loads((runs["tactile"] / "split.json").read_text())["val_recordings"][0]
    bag = tiny_dataset / "recordings" / rec
    whole = stream_verdicts(tactile, bag, rec)
    kept = _fed(tactile, bag, rec, FINGERTIPS, whole[len(whole) // 2].stamp_ns)
    assert 0 < len(kept) < len(whole) and tactile.silences == {FINGERTIPS: 1}
    assert tactile.dropped[f"{FINGERTIPS} silent"] >= len(whole) - len(kept)

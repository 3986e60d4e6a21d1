"""A verdict to watch (``fillsense.deploy.watch``): a replay written as one MCAP file reads
back, with the plain ``mcap`` reader and the project's own, as the camera it came from, the
crops and the verdicts the live classifier gave; a failed replay leaves no file; the
Foxglove layout in examples/ shows what the file holds. The command line on trained runs:
tests/test_export.py (test_the_stream_writes_an_mcap_to_watch)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from conftest import REPO, data_config
from fillsense.apps.stream import replay
from fillsense.bags.reader import Bag
from fillsense.bags.writer import BagWriteError, mcap_file
from fillsense.deploy.inputs import resolve_inputs
from fillsense.deploy.stream import LiftClassifier
from fillsense.deploy.watch import CROP, PREDICTION, VERDICT, VERDICT_CLASS, recording

LAYOUT = REPO / "examples" / "foxglove_layout.json"
RECORDING = "rec_0003"


class _Scores:
    """A model with an export's interface whose scores follow each sample's crop (its mean
    grey level), so that the verdicts change along the lift; ``fail_at``: the sample that
    raises, as a model that breaks mid-replay."""

    sequential, probabilities = False, True

    def __init__(self, classes: int, fail_at: int | None = None) -> None:
        self.classes, self.fail_at, self.calls = classes, fail_at, 0

    def initial_state(self, lifts: int = 1) -> list:
        return []

    def __call__(self, senses: dict, present=None):
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("the model broke")
        grey = senses["vision"].astype(np.float64).mean(axis=(1, 2, 3))
        logits = np.cos(np.arange(self.classes)[None] + grey[:, None] / 7.0)
        p = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
        return p.astype(np.float32), p.argmax(1)


def _classifier(tiny_dataset: Path, tmp_path: Path, fail_at: int | None = None):
    sidecar = {
        "data": data_config(tiny_dataset, tmp_path / "cache"),
        "senses": [{"name": "vision"}, {"name": "tactile"}],
        "run": {"path": "a scripted model"},
    }
    inputs = resolve_inputs(sidecar, tiny_dataset / "annotations.json")
    names = sidecar["data"]["class_names"]
    return LiftClassifier(_Scores(len(names), fail_at), inputs.settings, inputs.boxes, names)


def _watched(clf, bag: Path, out: Path) -> list:
    with recording(out, clf, bag) as watch:
        return replay(clf, bag, realtime=False, out=io.StringIO(), watch=watch)


def _decoded(path: Path) -> dict[str, list]:
    """Every message of the file by topic, in log time order, decoded by ``mcap_ros2`` from
    the schemas in the file: (log time, message)."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def test_a_replay_reads_back_as_its_camera_crops_and_verdicts(tiny_dataset, tmp_path):
    clf = _classifier(tiny_dataset, tmp_path)
    bag, out = tiny_dataset / "recordings" / RECORDING, tmp_path / "watch.mcap"
    verdicts = _watched(clf, bag, out)
    assert len(verdicts) > 3 and len({v.label for v in verdicts}) > 1  # the verdict changes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["watch.mcap"]  # no scratch left
    camera = clf.settings.images["vision"].topic
    source, got = Bag(bag), Bag(out)
    want_types = {
        camera: "sensor_msgs/msg/CompressedImage",
        CROP: "sensor_msgs/msg/CompressedImage",
        VERDICT: "vision_msgs/msg/Classification",
        VERDICT_CLASS: "vision_msgs/msg/Classification",
        PREDICTION: "vision_msgs/msg/Classification",
    }
    assert {t: i.type for t, i in got.topics.items()} == want_types
    counts = {t: i.count for t, i in got.topics.items()}
    n = len(verdicts)
    assert counts == {camera: source.topics[camera].count, CROP: n, VERDICT: n,
                      VERDICT_CLASS: n, PREDICTION: n}  # fmt: skip
    decoded = _decoded(out)  # the plain reader parses every schema and message
    assert {t: len(m) for t, m in decoded.items()} == counts

    # the camera: each message as in the bag, in its order, logged at its header stamp
    theirs = list(source.messages([camera]))
    ours = list(got.messages([camera], time_base="log"))
    assert [t for _, t, _, _ in ours] == [t for _, t, _, _ in theirs]
    for (_, _, _, a), (_, _, _, b) in zip(ours, theirs, strict=True):
        assert (a.format, a.header.frame_id, a.data) == (b.format, b.header.frame_id, b.data)

    # the crops: exactly the net's input (a lossless PNG), stamped and logged at its frame
    names = clf.class_names
    for (log_time, crop), v in zip(decoded[CROP], verdicts, strict=True):
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(crop.data, np.uint8), 1), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(rgb, v.sample.values["vision"])
        stamp = crop.header.stamp.sec * 10**9 + crop.header.stamp.nanosec
        assert stamp == log_time == v.sample.stamps["vision"] and crop.format == "png"
        assert crop.header.frame_id == "head_camera_color_optical_frame"
    # the verdicts: every class in the run's order, the values the classifier gave
    for topic, want in [(VERDICT, "running"), (PREDICTION, "scores")]:
        for (log_time, msg), v in zip(decoded[topic], verdicts, strict=True):
            assert log_time == v.stamp_ns
            assert [r.class_id for r in msg.results] == names
            assert [r.score for r in msg.results] == [float(p) for p in getattr(v, want)]
    for (_, msg), v in zip(decoded[VERDICT_CLASS], verdicts, strict=True):
        decided = [] if v.label is None else [(v.label, v.probability)]
        assert [(r.class_id, r.score) for r in msg.results] == decided
        assert v.label is None or v.running[names.index(v.label)] == v.probability
    # the running probabilities: each class's mean so far, the same float64 sums in the same
    # order as the classifier's, so equal to the bit
    means = np.cumsum([v.scores.astype(np.float64) for v in verdicts], 0)
    means /= np.arange(1, n + 1)[:, None]
    np.testing.assert_array_equal(np.stack([v.running for v in verdicts]), means)


def test_a_failed_replay_leaves_the_old_file_and_nothing_else(tiny_dataset, tmp_path):
    out = tmp_path / "watch.mcap"
    out.write_bytes(b"the last good replay")
    bag = tiny_dataset / "recordings" / RECORDING
    with pytest.raises(RuntimeError, match="the model broke"):
        _watched(_classifier(tiny_dataset, tmp_path, fail_at=3), bag, out)
    assert out.read_bytes() == b"the last good replay"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["watch.mcap"]
    no_message = pytest.raises(BagWriteError, match="no message was written")
    with no_message, mcap_file(tmp_path / "empty.mcap") as w:
        w.add_topic("/a", "vision_msgs/msg/Classification")
    with pytest.raises(BagWriteError, match="name the file .mcap"), mcap_file(tmp_path / "a.bag"):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["watch.mcap"]


def _paths(layout: dict) -> dict[str, list[str]]:
    """Each panel's message paths (Image: its topic), by panel id."""
    out = {}
    for pid, cfg in layout["configById"].items():
        kind = pid.split("!")[0]
        if kind == "Image":
            out[pid] = [cfg["imageMode"]["imageTopic"]]
        elif kind == "Plot":
            out[pid] = [p["value"] for p in cfg["paths"]]
        elif kind == "Indicator":
            out[pid] = [cfg["path"]]
        elif kind == "RawMessages":
            out[pid] = [cfg["topicPath"]]
    return out


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_foxglove_layout_shows_what_the_replay_writes(tiny_dataset, tmp_path):
    layout = json.loads(LAYOUT.read_text())
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])  # all placed
    paths = _paths(layout)
    assert sorted(paths) == sorted(layout["configById"])  # each panel shows a topic
    kinds = {pid.split("!")[0] for pid in paths}
    assert kinds == {"Image", "Plot", "Indicator", "RawMessages"}
    clf = _classifier(tiny_dataset, tmp_path)
    camera = clf.settings.images["vision"].topic
    written = {camera, CROP, VERDICT, VERDICT_CLASS, PREDICTION}  # the first test's topics
    shown = {p.split(".")[0] for ps in paths.values() for p in ps}
    assert shown == written
    # each plotted class is the one at that place in the file's results (the run's order)
    for pid, ps in paths.items():
        if pid.startswith("Plot!"):
            labels = [p["label"] for p in layout["configById"][pid]["paths"]]
            assert labels == clf.class_names
            assert ps == [f"{ps[0].split('.')[0]}.results[{i}].score" for i in range(len(labels))]
    rules = layout["configById"]["Indicator!verdict"]["rules"]
    assert sorted(r["rawValue"] for r in rules) == sorted(clf.class_names)


def test_the_live_view_serves_the_files_messages(tiny_dataset, tmp_path):
    """``--foxglove``: the server is given exactly the file's messages, topics and schemas, read
    back from the foxglove-sdk's own MCAP sink on the server's context (what a connected
    Foxglove is sent), with no client to wait for."""
    import foxglove

    from fillsense.deploy.live import Live

    clf = _classifier(tiny_dataset, tmp_path)
    bag = tiny_dataset / "recordings" / RECORDING
    kept, served = tmp_path / "kept.mcap", tmp_path / "served.mcap"
    context = foxglove.Context()
    with Live(port=0, context=context) as live:
        assert live.url.startswith("ws://127.0.0.1:") and live.server.port > 0
        sink = foxglove.open_mcap(served, context=context)
        with recording(kept, clf, bag, live) as watch:
            replay(clf, bag, realtime=False, out=io.StringIO(), watch=watch)
        sink.close()
    read = {}
    for path in (kept, served):
        with open(path, "rb") as f:
            reader = make_reader(f)
            read[path] = [
                (c.topic, c.message_encoding, s.name, s.encoding, s.data, m.log_time, m.data)
                for s, c, m in reader.iter_messages(log_time_order=True)
            ]
    assert len(read[served]) == sum(watch.counts.values()) > 0
    # one log time can hold several messages (a frame and its crop): order within it aside
    assert sorted(read[served]) == sorted(read[kept])

"""The ROS 2 node's parts that need no trained model: its launch file against the parameters
it declares, the stand-in's message classes (tests/ros2_stand_in.py) against the vendored
.msg text, and the live stream's silence rule (``ingest.causal.Silence``) on a tiny
recording. The node on trained exports, its typed verdicts and its README command are in
tests/test_export.py, beside the runs they need."""

from __future__ import annotations

import array
import json
import re
import runpy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import REPO, data_config
from fillsense.bags.msgdefs import MSGDEFS, fields
from fillsense.bags.reader import Bag
from fillsense.deploy.message_types import MessageTypesError, recorded_types, sidecar_types
from fillsense.ingest import ingest_settings, parse_data_config
from fillsense.ingest.causal import CausalIngest, Silence
from ros2_stand_in import StandIn, from_decoded, message_class, round_trip, to_plain

NODE = REPO / "examples" / "ros2_node.py"
LAUNCH = REPO / "examples" / "fillsense.launch.yaml"
JOINTS = "/right/open_manipulator_p/joint_states"
FINGERTIPS = "/right/AllSensors"


def declared(monkeypatch, bag: Path, *ros_args: str) -> tuple[dict, str]:
    """The parameters the node declares (their values), and why it stopped: with no model
    it declares them all, then says what to set."""
    stand_in = StandIn(bag).install(monkeypatch)
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(NODE))["main"](["ros2_node.py", "--ros-args", *ros_args])
    return stand_in.declared, str(stop.value)


def _launch_values(node: dict, args: dict) -> dict:
    """Each parameter of the launch file's node as launch_ros gives it: a $(var NAME) is the
    argument's default, and every substituted value is read as YAML."""
    out = {}
    for p in node["param"]:
        value = p["value"]
        if isinstance(value, str) and (m := re.fullmatch(r"\$\(var (\w+)\)", value)):
            value = None if args[m[1]] is None else yaml.safe_load(str(args[m[1]]))
        out[p["name"]] = value
    return out


def test_the_launch_file_sets_every_parameter_the_node_declares(tiny_dataset, monkeypatch):
    launch = yaml.safe_load(LAUNCH.read_text())["launch"]
    args = {a["arg"]["name"]: a["arg"].get("default") for a in launch if "arg" in a}
    (node,) = [a["node"] for a in launch if "node" in a]
    script = node["args"].replace("$(dirname)", str(LAUNCH.parent))
    assert node["exec"] == "python3" and Path(script).resolve() == NODE
    values = _launch_values(node, args)
    bag = tiny_dataset / "recordings" / "rec_0000"
    names, why = declared(monkeypatch, bag)
    assert "set the model" in why
    # use_sim_time: rclpy declares it itself; every other is the node's own
    assert set(values) - {"use_sim_time"} == set(names)
    assert values["use_sim_time"] is False
    # with the launch file's values (the model's a path) the node declares them all again:
    # each of them has the type of the node's default, as rclpy requires
    given = {k: v for k, v in values.items() if v is not None} | {"model": str(bag / "none")}
    got, why = declared(
        monkeypatch, bag, *[w for k, v in given.items() for w in ("-p", f"{k}:={json.dumps(v)}")]
    )
    assert "no such folder" in why  # past every parameter, to the model
    assert {k: got[k] for k in names if k != "model"} == {
        k: values[k] for k in names if k != "model"
    }


def test_a_parameter_of_another_type_and_an_unknown_choice_are_refused(tiny_dataset, monkeypatch):
    bag = tiny_dataset / "recordings" / "rec_0000"
    with pytest.raises(TypeError, match="fixed_box: declared double_array, given integer_array"):
        declared(monkeypatch, bag, "-p", "fixed_box:=[280, 60, 160, 160]")
    _, why = declared(monkeypatch, bag, "-p", "model:=m", "-p", "box_source:=guess")
    assert "box_source is 'guess': one of ['', 'annotations', 'fixed']" in why
    _, why = declared(monkeypatch, bag, "-p", "model:=m", "-p", "box_source:=fixed")
    assert "fixed_box:=[x, y, w, h]" in why


def test_the_stand_in_messages_are_the_vendored_types_and_round_trip(tiny_dataset, tmp_path):
    bag = Bag(tiny_dataset / "recordings" / "rec_0000")
    first = {}
    for topic, _, _, msg in bag.messages(list(bag.topics), "log", lazy=list(bag.topics)):
        first.setdefault(topic, msg)
    published = []
    for topic, msg in first.items():
        kind = bag.topics[topic].type
        ours = from_decoded(msg, kind)
        assert type(ours)._fields == fields(kind) and type(ours) is message_class(kind)
        published.append((topic, ours))
    # rclpy's types: a numeric sequence an array.array, a fixed-size array numpy's
    joints = dict(published)[JOINTS]
    assert isinstance(joints.position, array.array) and joints.position.typecode == "d"
    info = dict(published)["/head_camera/color/camera_info"]
    assert isinstance(info.k, np.ndarray) and info.k.shape == (9,)
    verdict = message_class("vision_msgs/msg/Classification")()
    verdict.results = [message_class("vision_msgs/msg/ObjectHypothesis")(class_id="a", score=0.5)]
    published.append(("/fillsense/verdict", verdict))
    published.append(("/json", message_class("std_msgs/msg/String")(data='{"a": 1}')))
    back = round_trip(published, tmp_path / "rt")
    assert back == [to_plain(m) for _, m in published]
    assert "vision_msgs/msg/Classification" in MSGDEFS and "std_msgs/msg/String" in MSGDEFS
    with pytest.raises(TypeError, match="no field"):
        message_class("vision_msgs/msg/ObjectHypothesis")(id="a")


def test_the_message_types_come_from_the_bags_or_the_sidecar(tiny_dataset, tmp_path):
    types = recorded_types(tiny_dataset, [JOINTS, FINGERTIPS], "the run R")
    assert types == {JOINTS: "sensor_msgs/msg/JointState", FINGERTIPS: "sensor_pkg/msg/AllSensors"}
    with pytest.raises(MessageTypesError, match="has no recordings/ folder"):
        recorded_types(tmp_path, [JOINTS], "the run R")
    with pytest.raises(MessageTypesError, match="no recording under .* has all of the topics"):
        recorded_types(tiny_dataset, [JOINTS, "/nowhere"], "the run R")
    assert sidecar_types({"message_types": types}, [JOINTS], tmp_path) == {JOINTS: types[JOINTS]}
    with pytest.raises(MessageTypesError, match="records no message type of .*export the run"):
        sidecar_types({}, [JOINTS], tmp_path)


def _feed(engine: CausalIngest, messages: list, cut_topic: str | None, cut_ns: int) -> list:
    """The messages through ``engine``, none of ``cut_topic`` after ``cut_ns``: (sample,
    the stamp of the message that released it; None: finish)."""
    out = []
    for topic, t, _, msg in messages:
        if topic != cut_topic or t <= cut_ns:
            out += [(s, t) for s in engine.push(topic, t, msg)]
    return out + [(s, None) for s in engine.finish()]


def test_a_silent_topic_releases_the_samples_that_wait_for_it(tiny_dataset, tmp_path):
    """The joints go silent mid-lift. By the stamps fed (not the wall clock), once nothing has
    come from them for three of the lead's sample periods, each sample waiting for them is
    given without them where that is allowed, else dropped and counted; without the rule
    (ingestion), the samples wait for the end and are dropped there."""
    cfg = data_config(tiny_dataset, tmp_path / "cache", ["data.causal=true"])
    s = replace(ingest_settings(parse_data_config(cfg)), stamps_only=("vision",))
    rec = "rec_0003"
    camera = s.images["vision"].topic
    engine = CausalIngest(s, {}, rec)
    messages = list(Bag(tiny_dataset / "recordings" / rec).messages(engine.topics, lazy=[camera]))
    whole = _feed(engine, messages, None, 0)
    assert engine.silences == {} and len(whole) > 6
    cut = whole[len(whole) // 2][0].lead_ns
    last = max(t for topic, t, _, _ in messages if topic == JOINTS and t <= cut)
    lead = [t for topic, t, _, _ in messages if topic == camera][:: s.images["vision"].every_nth]
    timeout = 3 * np.median(np.diff(lead[:11]))
    # time is the latest stamp fed: the joints are silent at the first message that takes
    # it past their last stamp + the timeout
    fed = [(t, topic) for topic, t, _, _ in messages if topic != JOINTS or t <= cut]
    now = np.maximum.accumulate([t for t, _ in fed])
    silent = int(np.argmax(now - last > timeout))
    silent_at, now_then = fed[silent][0], now[silent]

    allowed = CausalIngest(s, {}, rec, silence=Silence(may_miss=lambda senses: True))
    given = _feed(allowed, messages, JOINTS, cut)
    assert [g.lead_ns for g, _ in given] == [w.lead_ns for w, _ in whole]
    slop = s.slop_ms * 1e6
    for (g, at), (w, _) in zip(given, whole, strict=True):
        if g.lead_ns + slop < last:  # its partner came before the silence: as before
            assert g.missing == frozenset() and at is not None
            assert all(np.array_equal(g.values[m], w.values[m]) for m in w.values)
        elif g.lead_ns - slop > last:
            assert g.missing == {"proprio"} and "proprio" not in g.values
            assert np.array_equal(g.values["tactile"], w.values["tactile"])
            # released live: those it held up by the message that made them silent
            assert at == silent_at if g.lead_ns + slop < now_then else at > silent_at
    released = sum(1 for g, _ in given if g.missing)
    assert allowed.silences == {JOINTS: 1} and allowed.missing == {"proprio": released} and released

    refused = CausalIngest(s, {}, rec, silence=Silence(seconds=0.5))
    kept = _feed(refused, messages, JOINTS, cut)
    assert refused.dropped[f"{JOINTS} silent"] == len(whole) - len(kept) > 0
    assert all(not k.missing for k, _ in kept)
    off = CausalIngest(s, {}, rec)  # no rule: they wait, and are dropped at the end
    assert len(_feed(off, messages, JOINTS, cut)) == len(kept)
    assert off.dropped[f"no {JOINTS} within {s.slop_ms:g} ms"] == len(whole) - len(kept)
    assert off.silences == {}

    # the fingertips, which give the held phase, go silent: it stays as it last was (held)
    held = CausalIngest(s, {}, rec, silence=Silence(may_miss=lambda senses: True))
    without = _feed(held, messages, FINGERTIPS, cut)
    after = [(w, at) for w, at in without if w.lead_ns - slop > cut]
    assert after and all(w.missing == {"tactile"} and at is not None for w, at in after[:-1])
    assert held.silences == {FINGERTIPS: 1}

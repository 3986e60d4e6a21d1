#!/usr/bin/env python3
"""A ROS 2 node: fillsense's live classifier on the robot's own topics.

In a sourced ROS 2 workspace (rclpy, vision_msgs and the topics' message packages), with
fillsense installed in the same Python, or through examples/fillsense.launch.yaml:

    python examples/ros2_node.py --ros-args -p model:=outputs/export/tactile

Its settings are ROS parameters (PARAMETERS: each one's default and meaning). ``model`` is
an export folder (python -m fillsense.export; its sidecar gives each topic's message type)
or a run (its dataset's bags give them). Each topic of the model's data config is subscribed
(best effort, keep-last ``qos_depth``; remap them with ``-r``), and each new sample's running
verdict is published, reliably, on ``verdict_topic`` as vision_msgs/msg/Classification: the
header stamped with the sample's stamp, one ObjectHypothesis per class in the model's class
order (class_id its name), whose score is the lift's so far: the mean of its samples' class
probabilities (a hard vote's: vote shares), or a sequential kind's own verdict on the lift.
``verdict_format:=json`` publishes a std_msgs/String instead, with the report's per-lift
verdict. A topic silent past ``timeout_s`` holds up no sample (``LiftClassifier``); when the
container is let go the lift is flushed, its counts logged, and the next starts afresh.
tests/test_export.py runs this file against a stand-in rclpy fed from a bag."""

import json
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosidl_runtime_py.utilities import get_message
from std_msgs.msg import String
from vision_msgs.msg import Classification, ObjectHypothesis

from fillsense.stream import LiftClassifier

PARAMETERS = {  # name: (default, meaning); use_sim_time is rclpy's own (replay: the /clock)
    "model": ("", "an export folder or a run directory"),
    "verdict_topic": ("/fillsense/verdict", "where the verdict goes"),
    "verdict_format": ("classification", "classification (vision_msgs) or json (std_msgs)"),
    "box_source": ("", "the crop: '' the model's data config, annotations or fixed"),
    "annotations": ("", "box_source annotations: a COCO file of the frames (a replay)"),
    "recording": ("live", "box_source annotations: the bag's name in them"),
    "fixed_box": ([0.0, 0.0, 0.0, 0.0], "box_source fixed: x, y, w, h in the camera's pixels"),
    "qos_depth": (10, "keep-last depth of the sensor subscriptions"),
    "qos_reliability": ("best_effort", "the sensor subscriptions': best_effort or reliable"),
    "timeout_s": (0.0, "a topic silent this long holds up no sample (0: 3 lead periods)"),
}
RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


def classification(v, class_names) -> Classification:
    msg = Classification()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(v.stamp_ns), 1_000_000_000)
    msg.results = [
        ObjectHypothesis(class_id=c, score=float(s))
        for c, s in zip(class_names, v.running, strict=True)
    ]
    return msg


def as_json(v) -> String:
    return String(data=json.dumps({"stamp_ns": v.stamp_ns, "samples": v.samples,
        "verdict": v.label, "probability": v.probability, "rule": v.rule,
        "log_prob": v.log_prob, "held": v.held, "missing": list(v.missing)}))  # fmt: skip


def classifier(p: dict) -> LiftClassifier:
    """The model's classifier with the parameters' box source and timeout."""
    for name, allowed in (("box_source", ["", "annotations", "fixed"]),
                          ("verdict_format", ["classification", "json"]),
                          ("qos_reliability", list(RELIABILITY))):  # fmt: skip
        if p[name] not in allowed:
            raise ValueError(f"{name} is {p[name]!r}: one of {allowed}")
    boxes, fixed = None, None  # the model's data config's box source
    if p["box_source"] == "annotations":
        if not p["annotations"]:
            raise ValueError("box_source annotations needs annotations:=COCO_FILE")
        boxes = Path(p["annotations"])
    elif p["box_source"] == "fixed":
        if not (p["fixed_box"][2] > 0 and p["fixed_box"][3] > 0):
            raise ValueError("box_source fixed needs fixed_box:=[x, y, w, h] (w, h > 0)")
        fixed = list(p["fixed_box"])  # on the frames' own size, read from each frame
    if not Path(p["model"]).is_dir():
        raise ValueError(f"model:={p['model']}: no such folder (an export or a run)")
    timeout = p["timeout_s"] if p["timeout_s"] > 0 else None
    return LiftClassifier.from_folder(Path(p["model"]), boxes, None, timeout, fixed_box=fixed)


def main(argv=None) -> None:
    rclpy.init(args=argv)
    node = Node("fillsense_classifier")
    p = {k: node.declare_parameter(k, default).value for k, (default, _) in PARAMETERS.items()}
    try:
        if not p["model"]:
            raise ValueError("set the model: --ros-args -p model:=EXPORT_OR_RUN")
        clf = classifier(p)
        clf.reset(p["recording"])
        types = clf.message_types()
    except ValueError as e:  # fillsense's errors say what to set
        node.destroy_node()
        rclpy.shutdown()
        raise SystemExit(f"ros2_node: {e}") from None
    typed = p["verdict_format"] == "classification"
    reliable = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                          reliability=ReliabilityPolicy.RELIABLE)  # fmt: skip
    kind = Classification if typed else String
    publish = node.create_publisher(kind, p["verdict_topic"], reliable).publish
    sensors = QoSProfile(depth=p["qos_depth"], history=HistoryPolicy.KEEP_LAST,
                         reliability=RELIABILITY[p["qos_reliability"]])  # fmt: skip
    header, log = clf.settings.time_base == "header", node.get_logger()
    was_held, silent = [False], set()

    def callback(topic: str):
        def on_message(msg) -> None:
            if header:
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            else:  # the node's clock: the /clock of a replay under use_sim_time
                stamp = node.get_clock().now().nanoseconds
            verdicts = clf.feed(topic, stamp, msg)
            for gone in sorted(clf.silent - silent):
                log.warning(f"{gone} silent: samples go without it or are dropped")
            silent.clear()
            silent.update(clf.silent)
            if was_held[0] and not clf.held:  # let go: the lift is over
                verdicts += clf.finish()
                log.info(f"lift over: {clf.samples} samples, dropped {dict(clf.dropped)}, "
                         f"silent topics {dict(clf.silences)}")  # fmt: skip
                clf.reset(p["recording"])
            was_held[0] = clf.held
            for v in verdicts:
                publish(classification(v, clf.class_names) if typed else as_json(v))

        return on_message

    for topic in clf.topics:
        node.create_subscription(get_message(types[topic]), topic, callback(topic), sensors)
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()

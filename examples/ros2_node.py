"""A ROS 2 node: fillsense's live classifier on the robot's own topics.

In a sourced ROS 2 workspace (rclpy and the message packages of the topics), with fillsense
installed in the same Python:

    python examples/ros2_node.py MODEL --type /right/AllSensors=sensor_pkg/msg/AllSensors \
        --type /right/open_manipulator_p/joint_states=sensor_msgs/msg/JointState \
        --type /head_camera/color/image_raw/compressed=sensor_msgs/msg/CompressedImage

MODEL is a run, or an export folder (python -m fillsense.export). Each topic of the model's
data config is subscribed with its --type; every new sample's running verdict is published
as JSON (std_msgs/String) on --verdict-topic. When the container is let go the lift's last
samples are flushed and the next lift starts afresh. The node is a thin adapter: the
classifier is fillsense.stream.LiftClassifier (tests/test_export.py runs this file
against a stand-in rclpy fed from a bag).
"""

import argparse
import json
from pathlib import Path

import rclpy
from rclpy.node import Node
from rosidl_runtime_py.utilities import get_message
from std_msgs.msg import String

from fillsense.stream import LiftClassifier


def as_json(v) -> str:
    return json.dumps({"stamp_ns": v.stamp_ns, "samples": v.samples, "verdict": v.label,
                       "probability": v.probability, "rule": v.rule, "log_prob": v.log_prob,
                       "held": v.held})  # fmt: skip


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", type=Path, help="a run directory or an export folder")
    ap.add_argument("--type", action="append", default=[], metavar="TOPIC=pkg/msg/Type")
    ap.add_argument("--verdict-topic", default="/fillsense/verdict")
    ap.add_argument("--annotations", type=Path, help="COCO boxes (else data's fixed_box)")
    ap.add_argument("--recording", default="live", help="its name in --annotations (a replay)")
    ap.add_argument("--frame-size", type=int, nargs=2, metavar=("W", "H"))
    args = ap.parse_args(argv)
    export = (args.model / "model.json").exists() and not (args.model / "metrics.json").exists()
    make = LiftClassifier.from_export if export else LiftClassifier.from_run
    clf = make(args.model, args.annotations, args.frame_size)
    clf.reset(args.recording)
    types = dict(t.split("=", 1) for t in args.type)
    if missing := [t for t in clf.topics if t not in types]:
        raise SystemExit(f"ros2_node: give --type TOPIC=pkg/msg/Type for {missing}")
    header = clf.settings.time_base == "header"

    rclpy.init()
    node = Node("fillsense_classifier")
    publish = node.create_publisher(String, args.verdict_topic, 10).publish
    was_held = [False]

    def callback(topic: str):
        def on_message(msg) -> None:
            if header:
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            else:
                stamp = node.get_clock().now().nanoseconds
            verdicts = clf.feed(topic, stamp, msg)
            if was_held[0] and not clf.held:  # let go: the lift is over
                verdicts += clf.finish()
                clf.reset(args.recording)
            was_held[0] = clf.held
            for v in verdicts:
                publish(String(data=as_json(v)))

        return on_message

    for topic in clf.topics:
        node.create_subscription(get_message(types[topic]), topic, callback(topic), 50)
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()

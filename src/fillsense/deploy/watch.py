"""A verdict to watch: a bag replayed through the live classifier (``fillsense.stream RUN BAG
--output-mcap OUT.mcap``) as one MCAP file that Foxglove opens, beside the bag's camera;
with ``--foxglove``, live to Foxglove's WebSocket view (``deploy.live``, the same messages).

What the file holds, every message ROS 2 CDR of a standard type (``fillsense.bags`` writes
it, with the vendored definitions):

- each camera topic the run reads, every message of it as in the bag (its header stamp,
  format and bytes);
- ``/fillsense/crop`` (``/fillsense/crop/<sense>`` with several cameras): the crop each
  sample gave the net, a lossless PNG ``sensor_msgs/msg/CompressedImage`` of exactly the
  network input before normalisation: cropped, resized and colour-inverted where the run
  inverts (``data.preprocess.invert``), so what is seen is what the net saw;
- ``/fillsense/verdict``: the running verdict's probabilities, a
  ``vision_msgs/msg/Classification`` with every class in the run's order (Foxglove plots
  ``/fillsense/verdict.results[i].score``): each class's mean probability over the lift's
  samples so far (a sequential kind: its own step's);
- ``/fillsense/verdict_class``: the verdict itself, a ``Classification`` of one hypothesis
  (its class and probability), none while undecided (an Indicator panel shows its class);
- ``/fillsense/prediction``: the new sample's own scores, every class in order.

Log times are the stamps under the run's ``data.time_base``: a camera message's own, a crop's
its frame's, a verdict's its sample's (the lead sense's), so Foxglove's timeline shows each
crop on its frame. They are written as the replay decides them, a sample after the frames
that complete it; MCAP readers (Foxglove, ``mcap``'s ``log_time_order``) order by log time."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from typing import Any

import cv2
import numpy as np

from fillsense.bags.reader import Bag, LazyMessage
from fillsense.bags.writer import as_message, mcap_file
from fillsense.deploy.stream import LiftClassifier, Verdict

CROP = "/fillsense/crop"
VERDICT = "/fillsense/verdict"
VERDICT_CLASS = "/fillsense/verdict_class"
PREDICTION = "/fillsense/prediction"
IMAGE = "sensor_msgs/msg/CompressedImage"
CLASSIFICATION = "vision_msgs/msg/Classification"


def crop_topics(classifier: LiftClassifier) -> dict[str, str]:
    """Each camera sense the net reads (not one read for its stamps alone) -> its crop topic."""
    s = classifier.settings
    senses = [m for m in s.images if m not in s.stamps_only]
    return {m: CROP if len(senses) == 1 else f"{CROP}/{m}" for m in senses}


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def _classification(stamp_ns: int, pairs) -> dict[str, Any]:
    results = [{"class_id": c, "score": float(p)} for c, p in pairs]
    return {"header": _header(stamp_ns, ""), "results": results}


def png(rgb: np.ndarray) -> bytes:
    """An RGB uint8 image as PNG bytes (OpenCV writes BGR order)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} {rgb.dtype} image as PNG")
    return buf.tobytes()


class Watch:
    """Writes a replay into each of ``writers`` (a ``BagWriter``, a ``deploy.live.Live``):
    ``message`` for each bag message read (the cameras' are kept), ``verdict`` for each
    verdict. ``camera_types``: each camera topic's message type, as the bag records it.
    ``counts``: messages written, per topic."""

    def __init__(
        self, writers: list, classifier: LiftClassifier, camera_types: dict[str, str]
    ) -> None:
        self.writers, self.classifier = list(writers), classifier
        self.cameras = {c.topic: camera_types[c.topic] for c in classifier.settings.images.values()}
        self.crops = crop_topics(classifier)
        self._camera_of = {m: classifier.settings.images[m].topic for m in self.crops}
        topics = {**self.cameras, **dict.fromkeys(self.crops.values(), IMAGE)}
        topics |= dict.fromkeys((VERDICT, VERDICT_CLASS, PREDICTION), CLASSIFICATION)
        for writer in self.writers:
            for topic, msgtype in topics.items():
                writer.add_topic(topic, msgtype)
        self.frame_ids: dict[str, str] = {}  # each camera's, for its crops
        self.counts: Counter = Counter()

    def _write(self, topic: str, message: dict, log_time_ns: int, publish_ns=None) -> None:
        for writer in self.writers:
            writer.write(topic, message, int(log_time_ns), publish_ns)
        self.counts[topic] += 1

    def message(self, topic: str, stamp_ns: int, log_time_ns: int, msg: Any) -> None:
        """A bag message as the replay reads it (``Bag.messages``): the stamp under the time
        base and the bag's log time (kept as the publish time)."""
        if topic not in self.cameras:
            return
        decoded = msg.decode() if isinstance(msg, LazyMessage) else msg
        self.frame_ids[topic] = decoded.header.frame_id
        self._write(topic, as_message(decoded, self.cameras[topic]), stamp_ns, log_time_ns)

    def verdict(self, v: Verdict) -> None:
        names = self.classifier.class_names
        for m, topic in self.crops.items():
            if m not in v.sample.values:  # a sample that went on without this camera's frame
                continue
            stamp = v.sample.stamps[m]
            camera = self._camera_of[m]
            image = {
                "header": _header(stamp, self.frame_ids.get(camera, "")),
                "format": "png",
                "data": png(v.sample.values[m]),
            }
            self._write(topic, image, stamp)
        t = v.stamp_ns
        self._write(VERDICT, _classification(t, zip(names, v.running, strict=True)), t)
        decided = [] if v.label is None else [(v.label, v.probability)]
        self._write(VERDICT_CLASS, _classification(t, decided), t)
        self._write(PREDICTION, _classification(t, zip(names, v.scores, strict=True)), t)


@contextmanager
def recording(
    path: str | os.PathLike | None, classifier: LiftClassifier, bag: str | os.PathLike, live=None
) -> Iterator[Watch]:
    """A ``Watch`` of the replay of ``bag`` into the MCAP file ``path``, which appears whole
    when the block succeeds and not at all when it fails (``bags.writer.mcap_file``), and to
    ``live`` (a ``deploy.live.Live``; either may be None)."""
    bag = Bag(bag)
    bag.check_topics(classifier.topics)
    types = {name: info.type for name, info in bag.topics.items()}
    with ExitStack() as stack:
        writers = [] if path is None else [stack.enter_context(mcap_file(path))]
        yield Watch(writers + ([] if live is None else [live]), classifier, types)


__all__ = ["CROP", "PREDICTION", "VERDICT", "VERDICT_CLASS", "Watch", "crop_topics", "recording"]

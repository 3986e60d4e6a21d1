"""Each camera's box source at work (``box_config``): a ``Track`` per recording gives the
container's box at a frame's stamp, from the messages of the topics it reads besides the
camera (``observe``), under the offline or the causal rules.

- ``annotations`` (``annotations.Boxes``): the frame's own box, or offline one interpolated
  between annotated frames at most ``tolerance_ms`` apart; none: "no box";
- ``fixed`` (``annotations.FixedBox``): the one box;
- ``tf`` (``TfBoxes``): the hand frame's pose in the camera frame at the frame's stamp
  (``transforms.TransformBuffer``; causal: from transforms stamped at most ``sync.slop_ms``
  after the frame), a grid over the box around the hand projected by the CameraInfo's model
  (``camera_model``), the bounding box of its pixels clipped to the frame. A frame whose box
  lies partly behind the camera, or whose box centre projects outside the frame, is "hand
  out of view"; one outside the span of the transforms, "no tf at the frame". Frames before
  the grasp are outside the held phase (``data.held``), dropped as "not held" before any box
  is looked up. A frame of another size than the CameraInfo's is an error;
- ``detections`` (``DetectionBoxes``): the Detection2DArray stamped as the frame (a detector
  stamps its output with its input's stamp), its detection of the class id with the highest
  score, or of any class; else the last box at most ``hold_ms`` before the frame (looking
  back only, under both rules); else "no detection".

Every drop is counted by its reason, as ingestion's others (meta.json, the logs)."""

from __future__ import annotations

from bisect import bisect_left, insort
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fillsense.ingest.annotations import Boxes, FixedBox
from fillsense.ingest.box_config import (
    DEFAULT_TOLERANCE_MS,
    AnnotationsBox,
    BoxConfig,
    DetectionsBox,
    TfBox,
)
from fillsense.ingest.camera_model import CameraModel, CameraModelError
from fillsense.ingest.images import FrameSizeError, decode, header_size, image_size, preprocess
from fillsense.ingest.transforms import Extrapolation, TransformBuffer, TransformError

Box = tuple[float, float, float, float]
STAMP_NS = 1000  # stamps that passed through a float on the way: 256 ns apart near today's epoch
NO_BOX = "no box"  # the annotations' drop, as ingestion has always counted it


class BoxSourceError(ValueError):
    """A box source that cannot work on these messages (a frame no transform names); says
    which key to check."""


# what ingestion turns into an error naming the bag (every other box problem is a drop)
BOX_ERRORS = (BoxSourceError, FrameSizeError, CameraModelError)


def _stamp(header: Any) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@dataclass
class TfBoxes:
    """A camera's ``tf`` source. ``latched``: the live stream's last /tf_static message, which
    a later lift's track starts from (a latched topic is received once, at subscription)."""

    cfg: TfBox
    latched: Any = None

    def digest(self, recording: str) -> None:
        """Nothing beyond the bag and the settings (which key the cache)."""
        return None


@dataclass
class DetectionBoxes:
    """A camera's ``detections`` source."""

    cfg: DetectionsBox

    def digest(self, recording: str) -> None:
        """Nothing beyond the bag and the settings (which key the cache)."""
        return None


class Track:
    """The boxes of one recording of one camera. ``topics``: those it reads; ``done``: every
    message of the recording observed; ``frame_size``: the frames' (width, height) where the
    source knows it (None: each frame's own); ``size_from``: what says it, where a frame of
    another size is an error."""

    topics: frozenset[str] = frozenset()
    frame_size: tuple[int, int] | None = None
    size_from: str | None = None

    def __init__(self) -> None:
        self.done = False

    def observe(self, topic: str, msg: Any) -> None:
        """A message of one of ``topics``."""

    def ready(self, stamp: float) -> bool:
        """Whether the box of every frame stamped at or before ``stamp`` is final under the
        causal rules (nothing that arrives later changes it)."""
        return True

    def box(self, stamp: int, causal: bool) -> Box | str:
        """The box at a frame's stamp, or the reason there is none (the drop's name)."""
        raise NotImplementedError

    def check(self) -> None:
        """At the recording's end: raise where the source could not work at all."""


class _Annotated(Track):
    def __init__(self, boxes: Boxes, recording: str, tolerance_ms: float) -> None:
        super().__init__()
        self.boxes, self.recording, self.tolerance_ns = boxes, recording, tolerance_ms * 1e6

    def box(self, stamp: int, causal: bool) -> Box | str:
        if causal:
            found = self.boxes.own(self.recording, stamp)
        else:
            found = self.boxes.lookup(self.recording, stamp, self.tolerance_ns)
        if found is None:
            return NO_BOX
        self.frame_size = self.boxes.frame_size(self.recording)
        return found


class _Fixed(Track):
    def __init__(self, fixed: FixedBox) -> None:
        super().__init__()
        self.fixed, self.frame_size = fixed, fixed.size

    def box(self, stamp: int, causal: bool) -> Box | str:
        return self.fixed.box


def region_grid(offset, size, n: int = 3) -> np.ndarray:
    """``n``^3 points over the box (centre ``offset``, ``size``): its corners, edges and faces,
    whose pixels bound the box's image also where a wide lens bends its edges."""
    steps = np.linspace(-0.5, 0.5, n)
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(offset, float) + grid * np.asarray(size, float)


class _Tf(Track):
    def __init__(self, source: TfBoxes, recording: str, slop_ns: float, live: bool) -> None:
        super().__init__()
        c = self.cfg = source.cfg
        self.source, self.recording, self.slop, self.live = source, recording, slop_ns, live
        self.topics = frozenset((c.tf_topic, c.tf_static_topic, c.camera_info))
        self.size_from = f"the CameraInfo on {c.camera_info}"
        self.buffer = TransformBuffer()
        if live and source.latched is not None:
            self.buffer.add(source.latched, static=True)
        self.camera: CameraModel | None = None
        self.grid = region_grid(c.offset, c.size)
        self._unknown: str | None = None

    def observe(self, topic: str, msg: Any) -> None:
        c = self.cfg
        if topic == c.tf_topic:
            self.buffer.add(msg, static=False)
        if topic == c.tf_static_topic:
            self.buffer.add(msg, static=True)
            if self.live:
                self.source.latched = msg
        if topic == c.camera_info and self.camera is None:
            # one camera, one model: its first CameraInfo (a driver republishes the same one)
            self.camera = CameraModel.from_message(msg, topic)
            self.frame_size = self.camera.size

    def ready(self, stamp: float) -> bool:
        if self.done:
            return True
        if self.camera is None:
            return False
        return self.buffer.latest(self.cfg.camera_frame, self.cfg.hand_frame) > stamp + self.slop

    def box(self, stamp: int, causal: bool) -> Box | str:
        if self.camera is None:
            return "no camera_info"
        c = self.cfg
        try:
            rot, pos = self.buffer.lookup(
                c.camera_frame, c.hand_frame, stamp, until=stamp + self.slop if causal else None
            )
        except Extrapolation:
            return "no tf at the frame"
        except TransformError as e:
            if self.done:
                raise self._error(e) from None
            self._unknown = str(e)
            return "no tf at the frame"
        points = self.grid @ rot.T + pos
        centre = np.asarray(c.offset) @ rot.T + pos
        if (points[:, 2] <= 0).any():
            return "hand out of view"
        w, h = self.camera.size
        (cx, cy), uv = self.camera.project(centre[None])[0], self.camera.project(points)
        if not (0 <= cx < w and 0 <= cy < h):
            return "hand out of view"
        x0, y0 = max(float(uv[:, 0].min()), 0.0), max(float(uv[:, 1].min()), 0.0)
        x1, y1 = min(float(uv[:, 0].max()), float(w)), min(float(uv[:, 1].max()), float(h))
        return x0, y0, x1 - x0, y1 - y0

    def _error(self, e: Exception) -> BoxSourceError:
        return BoxSourceError(
            f"{self.recording}: the tf box source cannot look up {self.cfg.hand_frame!r} in "
            f"{self.cfg.camera_frame!r}: {e}; check box.tf.hand_frame, camera_frame and the "
            f"topics {self.cfg.tf_topic}, {self.cfg.tf_static_topic} in the data config"
        )

    def check(self) -> None:
        if self.camera is None:
            raise BoxSourceError(
                f"{self.recording}: no CameraInfo on {self.cfg.camera_info} (box.tf.camera_info): "
                "the tf box source projects with it"
            )
        if self._unknown is not None:
            try:
                self.buffer.lookup(self.cfg.camera_frame, self.cfg.hand_frame, 0)
            except Extrapolation:
                return  # the frames are known now: only frames before their first transforms
            except TransformError as e:
                raise self._error(e) from None


def pick_detection(msg: Any, class_id: str | None) -> Box | None:
    """The box of a Detection2DArray's detection of ``class_id`` with the highest score (of any
    class where None), as (x, y, w, h); None where it has none."""
    best, score = None, -np.inf
    for det in msg.detections:
        for result in det.results:
            hyp = result.hypothesis
            if (class_id is None or hyp.class_id == class_id) and hyp.score > score:
                best, score = det.bbox, hyp.score
    if best is None:
        return None
    cx, cy = best.center.position.x, best.center.position.y
    return cx - best.size_x / 2, cy - best.size_y / 2, float(best.size_x), float(best.size_y)


class _Detected(Track):
    def __init__(self, source: DetectionBoxes) -> None:
        super().__init__()
        self.cfg = source.cfg
        self.topics = frozenset((self.cfg.topic,))
        self.t: list[int] = []
        self.boxes: list[Box | None] = []

    def observe(self, topic: str, msg: Any) -> None:
        stamp = _stamp(msg.header)
        i = bisect_left(self.t, stamp)
        insort(self.t, stamp)
        self.boxes.insert(i, pick_detection(msg, self.cfg.class_id))

    def ready(self, stamp: float) -> bool:
        return self.done or (bool(self.t) and self.t[-1] >= stamp)

    def box(self, stamp: int, causal: bool) -> Box | str:
        i = bisect_left(self.t, stamp - STAMP_NS)
        if i < len(self.t) and abs(self.t[i] - stamp) <= STAMP_NS and self.boxes[i] is not None:
            return self.boxes[i]
        hold = self.cfg.hold_ms * 1e6
        while i > 0 and stamp - self.t[i - 1] <= hold:
            i -= 1
            if self.boxes[i] is not None:
                return self.boxes[i]
        return "no detection"


@dataclass
class Tracks:
    """The tracks of one recording's cropped cameras, and the topics they read."""

    by_sense: dict[str, Track] = field(default_factory=dict)

    @property
    def topics(self) -> set[str]:
        return {t for tr in self.by_sense.values() for t in tr.topics}

    def observe(self, topic: str, msg: Any) -> None:
        for tr in self.by_sense.values():
            if topic in tr.topics:
                tr.observe(topic, msg)

    def ready(self, stamp: float) -> bool:
        return all(tr.ready(stamp) for tr in self.by_sense.values())

    def finish(self) -> None:
        for tr in self.by_sense.values():
            tr.done = True

    def check(self) -> None:
        for tr in self.by_sense.values():
            tr.check()


def track(source: Any, box: BoxConfig, recording: str, slop_ns: float, live: bool) -> Track:
    """The track of ``source`` (what ``deploy.inputs`` or the cache resolved for a camera of
    box config ``box``) on one recording."""
    if isinstance(source, TfBoxes):
        return _Tf(source, recording, slop_ns, live)
    if isinstance(source, DetectionBoxes):
        return _Detected(source)
    if isinstance(source, FixedBox):
        return _Fixed(source)
    annotated = box.sections.get("annotations")
    tolerance = (
        annotated.tolerance_ms if isinstance(annotated, AnnotationsBox) else DEFAULT_TOLERANCE_MS
    )
    return _Annotated(source, recording, tolerance)


def dataset_boxes(s) -> dict[str, Any]:
    """Each camera's box source for ingesting the dataset of the settings ``s``
    (``IngestSettings``); AnnotationError where an annotations file cannot be used."""
    out: dict[str, Any] = {}
    for m, camera in s.images.items():
        cfg = camera.box.settings
        if isinstance(cfg, AnnotationsBox):
            out[m] = Boxes.load(s.dataset_dir / cfg.file)
        elif isinstance(cfg, TfBox):
            out[m] = TfBoxes(cfg)
        elif isinstance(cfg, DetectionsBox):
            out[m] = DetectionBoxes(cfg)
        else:
            out[m] = FixedBox(list(cfg.box))
    return out


def tracks(boxes: dict[str, Any], s, recording: str, live: bool) -> Tracks:
    """The tracks of every cropped camera of the settings ``s`` (``IngestSettings``)."""
    return Tracks(
        {
            m: track(boxes[m], c.box, recording, s.slop_ms * 1e6, live)
            for m, c in s.cropped.items()
            if m in boxes
        }
    )


def crop(tr: Track, msg: Any, box: Box, s, topic: str) -> np.ndarray:
    """The network input of one frame (``images.preprocess``) by the size its source says,
    else the frame's own; FrameSizeError (naming ``topic``) where they disagree."""
    size = image_size(msg) or tr.frame_size
    if tr.size_from or size is None:
        own = header_size(msg)
        if own is None:  # a header this reader does not parse: the decoded frame's
            img, _ = decode(msg)
            own = img.shape[1], img.shape[0]
        if tr.size_from and own != tr.frame_size:
            raise FrameSizeError(
                f"{topic}: a frame is {own[0]}x{own[1]}, {tr.size_from} says "
                f"{tr.frame_size[0]}x{tr.frame_size[1]}"
            )
        size = size or own
    try:
        return preprocess(
            msg,
            box,
            size,
            out_size=s.image_size,
            margin=s.margin,
            invert=s.invert,
            size_from=tr.size_from,
        )
    except FrameSizeError as e:
        raise FrameSizeError(f"{topic}: {e}") from None

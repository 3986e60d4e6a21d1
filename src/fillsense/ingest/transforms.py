"""A transform buffer, as tf2's: the frames of ``/tf`` and ``/tf_static``
(tf2_msgs/TFMessage) by their transforms' header stamps, and the pose of one frame in
another at a stamp along the chain that joins them. A dynamic transform is interpolated
between its two neighbouring stamps (translation linearly, rotation by slerp), never
extrapolated; a static one holds at every stamp. ROS's own tf2 is not installable here: this
is the part of it that fillsense needs, on the bags' decoded messages.

Conventions (REP 103, tf2): a TransformStamped of ``header.frame_id`` P and
``child_frame_id`` C gives C's pose in P, ``x_P = R x_C + t``."""

from __future__ import annotations

from bisect import bisect_left, bisect_right, insort
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class TransformError(LookupError):
    """A pose that cannot be looked up; the message says which frame and why."""


class UnknownFrame(TransformError):
    """A frame no transform has named (yet)."""


class NotConnected(TransformError):
    """Two frames of separate trees."""


class Extrapolation(TransformError):
    """A stamp outside the span of a dynamic transform's stamps: tf2 would extrapolate."""


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w), normalised here, as a rotation matrix."""
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    """The rotation ``w`` of the way from q0 to q1 along the shorter arc (unit quaternions)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0:  # q and -q are one rotation: take the nearer of the two
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly one rotation: the chord is the arc to float precision
        q = q0 + w * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - w) * theta) * q0 + np.sin(w * theta) * q1) / np.sin(theta)


@dataclass
class _Edge:
    """One child frame's transforms from its parent: one static, or stamped ones in order."""

    parent: str
    static: bool
    t: list[int] = field(default_factory=list)
    values: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (q, t)

    def at(self, stamp: int, until: float | None, child: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) at ``stamp`` from the transforms stamped at or before ``until``."""
        if self.static:
            q, p = self.values[-1]
            return quaternion_matrix(q), p
        n = len(self.t) if until is None else bisect_right(self.t, until)
        i = bisect_left(self.t, stamp, 0, n)
        if i < n and self.t[i] == stamp:
            q, p = self.values[i]
            return quaternion_matrix(q), p
        if i == 0 or i == n:
            span = f"{self.t[0]}..{self.t[n - 1]}" if n else "none yet"
            raise Extrapolation(
                f"{self.parent} -> {child} at {stamp} ns: its transforms span {span} ns"
                + ("" if until is None else f" (up to the cut-off {int(until)} ns)")
            )
        (q0, p0), (q1, p1) = self.values[i - 1], self.values[i]
        w = (stamp - self.t[i - 1]) / (self.t[i] - self.t[i - 1])
        return quaternion_matrix(slerp(q0, q1, w)), (1 - w) * p0 + w * p1


class TransformBuffer:
    """``add(message, static)`` each TFMessage; ``lookup(target, source, stamp)`` -> (R, t)
    with ``x_target = R x_source + t``."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}  # child frame -> its transforms

    @property
    def frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def add(self, message: Any, static: bool) -> None:
        """Every transform of a tf2_msgs/TFMessage (as the bags decode it)."""
        for tr in message.transforms:
            stamp = tr.header.stamp.sec * 1_000_000_000 + tr.header.stamp.nanosec
            r, p = tr.transform.rotation, tr.transform.translation
            self.add_transform(
                tr.header.frame_id,
                tr.child_frame_id,
                stamp,
                np.array([r.x, r.y, r.z, r.w], float),
                np.array([p.x, p.y, p.z], float),
                static,
            )

    def add_transform(
        self, parent: str, child: str, stamp: int, q: np.ndarray, p: np.ndarray, static: bool
    ) -> None:
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or edge.static != static:
            # a frame moved to another parent, or between /tf and /tf_static: its latest
            # publisher wins, as in tf2
            edge = self._edges[child] = _Edge(parent, static)
        if static:
            edge.t, edge.values = [stamp], [(q, p)]
            return
        i = bisect_left(edge.t, stamp)
        if i < len(edge.t) and edge.t[i] == stamp:  # republished: the newer value wins
            edge.values[i] = (q, p)
            return
        insort(edge.t, stamp)
        edge.values.insert(i, (q, p))

    def latest(self, target: str, source: str) -> float:
        """The earliest of the latest stamps of the dynamic transforms on the chain between
        the two frames (inf: all static; -inf: a frame not known yet): a lookup at or before
        it can no longer change as later transforms arrive in stamp order."""
        try:
            up, down = self._chain(source), self._chain(target)
        except TransformError:
            return -np.inf
        if up[-1] != down[-1]:
            return -np.inf
        edges = [self._edges[f] for f in {*up[:-1], *down[:-1]}]
        return min((e.t[-1] for e in edges if not e.static), default=np.inf)

    def _chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to its tree's root."""
        chain = [frame]
        while (edge := self._edges.get(chain[-1])) is not None:
            if edge.parent in chain:
                raise TransformError(f"the tf tree has a loop through {edge.parent}")
            chain.append(edge.parent)
        return chain

    def lookup(
        self, target: str, source: str, stamp: int, until: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``source``'s pose in ``target`` at ``stamp``; ``until``: use only the transforms
        stamped at or before it (the causal rules' cut-off)."""
        known = self.frames
        for frame in (target, source):
            if frame not in known:
                raise UnknownFrame(
                    f"no transform names the frame {frame!r} (the tf tree has "
                    f"{sorted(known) or 'no frames yet'})"
                )
        up, down = self._chain(source), self._chain(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise NotConnected(
                f"{source!r} (tree of {up[-1]!r}) and {target!r} (tree of {down[-1]!r}) are "
                "not connected by any transform"
            )
        rot_s, pos_s = self._to_ancestor(up, common, stamp, until)
        rot_t, pos_t = self._to_ancestor(down, common, stamp, until)
        # x_common = Rs x_source + ts = Rt x_target + tt
        return rot_t.T @ rot_s, rot_t.T @ (pos_s - pos_t)

    def _to_ancestor(self, chain: list[str], ancestor: str, stamp: int, until):
        rot, pos = np.eye(3), np.zeros(3)
        for child in chain[: chain.index(ancestor)]:
            r, p = self._edges[child].at(stamp, until, child)
            rot, pos = r @ rot, r @ pos + p
        return rot, pos

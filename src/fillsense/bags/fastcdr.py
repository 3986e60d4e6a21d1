"""Fast CDR decoders for the high-rate sensor types, used only when the schema embedded in
the file is exactly the known definition (comments aside); anything else goes through
mcap_ros2's generic decoder. The generic decoder unpacks arrays element by element, which
made JointState and AllSensors cost more than the camera frames during ingestion."""

from __future__ import annotations

import re
import struct
from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

from fillsense.bags.msgdefs import MSGDEFS, SEPARATOR

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")


def _sections(text: str) -> frozenset[str]:
    """Schema text as a set of normalised sections (order of dependencies does not matter)."""
    out = []
    for sec in text.split(SEPARATOR):
        lines = []
        for line in sec.splitlines():
            line = re.sub(r"#.*", "", line).strip()
            if line:
                lines.append(" ".join(line.split()))
        out.append("\n".join(lines))
    return frozenset(out)


class _Buf:
    __slots__ = ("data", "pos")

    def __init__(self, data: bytes) -> None:
        if data[:2] not in (b"\x00\x01", b"\x00\x03"):  # little-endian CDR / PL_CDR
            raise ValueError("not little-endian CDR")
        self.data, self.pos = data, 4

    def align(self, n: int) -> None:
        r = (self.pos - 4) % n
        if r:
            self.pos += n - r

    def u32(self) -> int:
        self.align(4)
        (v,) = _U32.unpack_from(self.data, self.pos)
        self.pos += 4
        return v

    def string(self) -> str:
        n = self.u32()
        s = self.data[self.pos : self.pos + n - 1].decode()
        self.pos += n
        return s

    def header(self) -> SimpleNamespace:
        sec, nanosec = _STAMP.unpack_from(self.data, self.pos)
        self.pos += 8
        return SimpleNamespace(
            stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=self.string()
        )

    def f64_array(self) -> np.ndarray:
        n = self.u32()
        if n:
            self.align(8)
        a = np.frombuffer(self.data, "<f8", n, self.pos)
        self.pos += 8 * n
        return a


_names_cache: dict[bytes, tuple[list[str], int, bytes]] = {}


def _joint_state(data: bytes) -> SimpleNamespace:
    b = _Buf(data)
    header = b.header()
    # Drivers publish the same joint names in every message: decode that block once.
    start = b.pos
    probe = bytes(data[start : start + 64])
    hit = _names_cache.get(probe)
    if hit is not None and data[start : start + hit[1]] == hit[2]:
        names, b.pos = hit[0], start + hit[1]
    else:
        names = [b.string() for _ in range(b.u32())]
        if len(_names_cache) > 64:
            _names_cache.clear()
        _names_cache[probe] = (names, b.pos - start, bytes(data[start : b.pos]))
    return SimpleNamespace(
        header=header,
        name=names,
        position=b.f64_array(),
        velocity=b.f64_array(),
        effort=b.f64_array(),
    )


def _all_sensors(data: bytes) -> SimpleNamespace:
    b = _Buf(data)
    header = b.header()
    (length,) = struct.unpack_from("<b", data, b.pos)
    b.pos += 1
    n = b.u32()
    sensors = []
    for _ in range(n):
        (sid,) = struct.unpack_from("<b", data, b.pos)
        b.pos += 1
        b.align(8)
        fx, fy, fz, ab, yaw, pitch = struct.unpack_from("<qqqddd", data, b.pos)
        b.pos += 48
        present, is3d = struct.unpack_from("<??", data, b.pos)
        b.pos += 2
        sensors.append(
            SimpleNamespace(
                id=sid,
                fx=fx,
                fy=fy,
                fz=fz,
                abs=ab,
                yaw=yaw,
                pitch=pitch,
                is_present=present,
                is_3d=is3d,
            )
        )
    return SimpleNamespace(header=header, length=length, data=sensors)


_FAST: dict[str, tuple[frozenset[str], Callable[[bytes], SimpleNamespace]]] = {
    "sensor_msgs/msg/JointState": (_sections(MSGDEFS["sensor_msgs/msg/JointState"]), _joint_state),
    "sensor_pkg/msg/AllSensors": (_sections(MSGDEFS["sensor_pkg/msg/AllSensors"]), _all_sensors),
}


def fast_decoder(name: str, schema_text: str) -> Callable[[bytes], SimpleNamespace] | None:
    known = _FAST.get(name)
    if known is None or _sections(schema_text) != known[0]:
        return None
    return known[1]


def has_leading_header(schema_text: str) -> bool:
    """True when the message starts with std_msgs/Header: its stamp is the first 8 bytes."""
    first = next(
        (
            ln.split()
            for ln in schema_text.splitlines()
            if ln.strip() and not ln.strip().startswith("#")
        ),
        [],
    )
    return len(first) >= 2 and first[0] in ("std_msgs/Header", "std_msgs/msg/Header", "Header")


def peek_stamp(data: bytes) -> int:
    sec, nanosec = _STAMP.unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec

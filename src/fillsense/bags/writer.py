"""A rosbag2 folder writer: ``metadata.yaml`` plus ``<name>_<i>.mcap`` files, as
``ros2 bag record -s mcap`` lays them out (profile ``ros2``, ``ros2msg`` schemas, ``cdr``
messages, chunked and compressed), optionally split by size like ``--max-bag-size``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic

from fillsense import __version__
from fillsense.bags.fastcdr import fast_encoder
from fillsense.bags.msgdefs import _PRIMITIVES, MSGDEFS, fields

# What `ros2 bag record` stores for a default sensor-data subscription.
_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n"
    "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
    "  avoid_ros_namespace_conventions: false"
)
# What `ros2 bag record` stores for /tf_static: tf2's static broadcaster publishes it
# reliable and transient-local (latched), keep-last 1, so a late subscriber still gets it.
QOS_TRANSIENT_LOCAL = (
    "- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 0\n"
    "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
    "  avoid_ros_namespace_conventions: false"
)
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class BagWriteError(ValueError):
    """A message that does not fit its topic's type, or a misuse of the writer."""


def _check(value: Any, ftype: str, where: str) -> None:
    """Raise on values the CDR encoder would silently zero, pad or reject."""
    base, is_array = ftype.split("[")[0], "[" in ftype
    if is_array:
        size = ftype.split("[")[1].rstrip("]")
        if size and isinstance(value, list | tuple) and len(value) != int(size):
            # mcap_ros2 pads or truncates a fixed-size array without a word
            raise BagWriteError(f"{where}: {ftype} needs {size} values, got {len(value)}")
        if base == "uint8":
            if not isinstance(value, bytes | bytearray):
                raise BagWriteError(f"{where}: uint8[] must be bytes, got {type(value).__name__}")
            return
        if not isinstance(value, list | tuple):
            raise BagWriteError(
                f"{where}: {ftype} must be a list, got {type(value).__name__}"
                " (numpy arrays: use .tolist())"
            )
        for i, item in enumerate(value[:1]):
            _check(item, base, f"{where}[{i}]")
        return
    if base in _PRIMITIVES:
        return
    if not isinstance(value, dict):
        raise BagWriteError(f"{where}: {base} must be a dict, got {type(value).__name__}")
    names = [n for _, n in fields(base)]
    missing, extra = set(names) - set(value), set(value) - set(names)
    if missing or extra:
        raise BagWriteError(
            f"{where} ({base}): missing fields {sorted(missing)}, unknown fields {sorted(extra)}"
        )
    for t, n in fields(base):
        _check(value[n], t, f"{where}.{n}")


def check_message(message: Any, msgtype: str, where: str) -> None:
    """Raise ``BagWriteError`` naming the field where ``message`` (a dict) does not fit
    ``msgtype`` (``pkg/msg/Type``), as ``BagWriter.write`` checks a topic's messages."""
    _check(message, msgtype.replace("/msg/", "/"), where)


def cdr_encoder(msgtype: str) -> Callable[[dict[str, Any]], bytes]:
    """``msgtype``'s CDR encoder: the fast one where there is one (``fastcdr``), else
    mcap_ros2's from the vendored definition."""
    if msgtype not in MSGDEFS:
        raise BagWriteError(f"no message definition for {msgtype!r}; known: {sorted(MSGDEFS)}")
    return fast_encoder(msgtype) or serialize_dynamic(msgtype, MSGDEFS[msgtype])[msgtype]


class BagWriter:
    """Write one recording into the folder ``bag_dir`` (created; must not exist yet).

    Use as a context manager; ``close()`` finishes every file and writes ``metadata.yaml``
    last, so a folder with a metadata file is a complete bag.
    """

    def __init__(
        self,
        bag_dir: str | os.PathLike,
        *,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        max_file_bytes: int | None = None,
        ros_distro: str = "jazzy",
    ) -> None:
        if compression not in _COMPRESSION:
            raise BagWriteError(
                f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}"
            )
        self.dir = Path(bag_dir)
        self.dir.mkdir(parents=True, exist_ok=False)
        self._compression = _COMPRESSION[compression]
        self._chunk_size = chunk_size
        self._max_file_bytes = max_file_bytes
        self._ros_distro = ros_distro
        self._types: dict[str, str] = {}
        self._qos: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self._files: list[dict[str, Any]] = []
        self._stream = None
        self._writer: McapWriter | None = None
        self._channels: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._checked: set[str] = set()
        self._fast: set[str] = set()  # message types with a fast encoder
        self._closed = False

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None) -> None:
        """``qos``: the offered QoS profiles as rosbag2 stores them (YAML text); by default
        a sensor-data subscription's, ``QOS_TRANSIENT_LOCAL`` for a latched topic."""
        if self._writer is not None:
            raise BagWriteError(f"topic {topic}: add every topic before the first write")
        if msgtype not in MSGDEFS:
            raise BagWriteError(
                f"topic {topic}: no message definition for {msgtype!r}; known: {sorted(MSGDEFS)}"
            )
        self._types[topic] = msgtype
        self._qos[topic] = qos or _QOS
        self._counts.setdefault(topic, 0)
        if msgtype not in self._encoders:
            if fast_encoder(msgtype) is not None:
                self._fast.add(msgtype)
            self._encoders[msgtype] = cdr_encoder(msgtype)

    def _open_file(self) -> None:
        path = self.dir / f"{self.dir.name}_{len(self._files)}.mcap"
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in _close_file
        self._writer = McapWriter(
            self._stream, chunk_size=self._chunk_size, compression=self._compression
        )
        self._writer.start(profile="ros2", library=f"fillsense {__version__}")
        # rosbag2 repeats the topic's QoS in the channel; readers (rosbags) match on it.
        schemas = {
            t: self._writer.register_schema(t, SchemaEncoding.ROS2, MSGDEFS[t].encode())
            for t in sorted(set(self._types.values()))
        }
        self._channels = {
            topic: self._writer.register_channel(
                topic,
                MessageEncoding.CDR,
                schemas[t],
                metadata={"offered_qos_profiles": self._qos[topic], "topic_type_hash": ""},
            )
            for topic, t in self._types.items()
        }
        self._files.append({"path": path.name, "start": None, "end": None, "count": 0})

    def _close_file(self) -> None:
        if self._writer is not None:
            try:
                self._writer.finish()
            finally:
                self._stream.close()
                self._writer = self._stream = None

    def write(
        self,
        topic: str,
        message: dict[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        if self._closed:
            raise BagWriteError(f"{self.dir}: write after close")
        if topic not in self._types:
            raise BagWriteError(f"topic {topic} was not added (add_topic) before writing")
        msgtype = self._types[topic]
        count = self._counts[topic]
        if topic not in self._checked or msgtype not in self._fast:
            # mcap_ros2's encoder writes a missing field as zeros: every message it encodes is
            # checked; the fast encoders fail on one (below), so only a topic's first is
            where = topic if topic not in self._checked else f"{topic} message {count}"
            _check(message, msgtype.replace("/msg/", "/"), where)
            self._checked.add(topic)
        if self._writer is None:
            self._open_file()
        try:
            data = self._encoders[msgtype](message)
        except Exception as e:  # only the first message of a topic is checked before encoding
            where = f"{topic} message {count}"
            _check(message, msgtype.replace("/msg/", "/"), where)  # names the field, if it can
            raise BagWriteError(f"{where} ({msgtype}): cannot be encoded: {e!r}") from e
        self._writer.add_message(
            self._channels[topic],
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns or log_time_ns,
            sequence=count,
        )
        f = self._files[-1]
        f["start"] = log_time_ns if f["start"] is None else min(f["start"], log_time_ns)
        f["end"] = log_time_ns if f["end"] is None else max(f["end"], log_time_ns)
        f["count"] += 1
        self._counts[topic] += 1
        if self._max_file_bytes and self._stream.tell() >= self._max_file_bytes:
            self._close_file()

    def close(self) -> Path:
        if self._closed:
            return self.dir
        self._close_file()
        self._closed = True
        files = [f for f in self._files if f["count"]]
        start = min((f["start"] for f in files), default=0)
        end = max((f["end"] for f in files), default=0)
        info = {
            "version": 8,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(self._counts.values()),
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t,
                        "type": self._types[t],
                        "serialization_format": "cdr",
                        "offered_qos_profiles": self._qos[t],
                        "type_description_hash": "",
                    },
                    "message_count": self._counts[t],
                }
                for t in self._types
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f["path"] for f in files],
            "files": [
                {
                    "path": f["path"],
                    "starting_time": {"nanoseconds_since_epoch": f["start"]},
                    "duration": {"nanoseconds": f["end"] - f["start"]},
                    "message_count": f["count"],
                }
                for f in files
            ],
            "custom_data": None,
            "ros_distro": self._ros_distro,
        }
        tmp = self.dir / "metadata.yaml.tmp"
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        os.replace(tmp, self.dir / "metadata.yaml")
        return self.dir

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            # Leave no metadata.yaml: the folder does not look like a complete bag.
            self._close_file()
            self._closed = True


def as_message(decoded: Any, msgtype: str) -> dict[str, Any]:
    """A message as the reader decoded it (mcap_ros2's class or a fast decoder's namespace)
    as the dict ``BagWriter.write`` takes, field by field of ``msgtype``'s vendored definition:
    a message read from one bag, written into another."""
    out: dict[str, Any] = {}
    for ftype, name in fields(msgtype):
        try:
            value = getattr(decoded, name)
        except AttributeError:
            raise BagWriteError(f"{msgtype}: the message has no field {name!r}") from None
        base, is_array = ftype.split("[")[0], "[" in ftype
        if base not in _PRIMITIVES:
            value = [as_message(v, base) for v in value] if is_array else as_message(value, base)
        elif is_array:
            value = bytes(value) if base == "uint8" else np.asarray(value).tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[name] = value
    return out


@contextmanager
def mcap_file(path: str | os.PathLike, **options: Any) -> Iterator[BagWriter]:
    """A ``BagWriter`` (``options``: its own, unsplit) whose recording becomes the single
    ``.mcap`` file ``path``, what a viewer such as Foxglove opens, once the block succeeds.
    It is written in a temporary folder beside ``path`` and renamed: a failed block, or one
    that wrote no message, leaves ``path`` as it was and nothing else."""
    path = Path(path)
    if path.suffix != ".mcap":
        raise BagWriteError(f"{path}: name the file .mcap")
    if options.get("max_file_bytes"):
        raise BagWriteError(f"{path}: a single file is not split (no max_file_bytes)")
    path.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent))
    try:
        with BagWriter(scratch / path.stem, **options) as writer:
            yield writer
        if not writer._files:
            raise BagWriteError(f"{path}: no message was written; nothing to save")
        os.replace(writer.dir / writer._files[0]["path"], path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

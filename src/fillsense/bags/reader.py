"""Read ROS 2 bags (a rosbag2 folder of split ``.mcap`` files, or a bare ``.mcap``), streaming
decoded messages of chosen topics with the schemas embedded in the file."""

from __future__ import annotations

import re
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory, McapROS2DecodeError
from zstandard import ZstdError

from fillsense.bags import chunks
from fillsense.bags.fastcdr import fast_decoder, has_leading_header, peek_stamp

TIME_BASES = ("header", "log")
# rosbag2 storages: mcap (the default since ROS 2 Iron), sqlite3 (Humble's default, read with
# the rosbags library)
STORAGES = ("mcap", "sqlite3")
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class BagReadError(ValueError):
    """A bag that cannot be read as asked; the message names the file or topic."""


class MissingTopics(BagReadError):
    """Topics asked of a bag that it does not have: ``missing``, of the bag's ``topics``
    (for a caller that names where the asked topics come from)."""

    def __init__(self, message: str, missing: list[str], topics: list[str]) -> None:
        super().__init__(message)
        self.missing, self.topics = missing, topics

    def __reduce__(self):  # from a worker process: rebuilt with its arguments
        return type(self), (str(self), self.missing, self.topics)


# what the mcap reader raises on a damaged file (a damaged zstd chunk: the decompressor's own)
_MCAP_ERRORS = (McapError, struct.error, ValueError, EOFError, ZstdError)
_DECODE_ERRORS = (
    McapError,
    ZstdError,
    McapROS2DecodeError,
    struct.error,
    ValueError,
    EOFError,
    IndexError,
    KeyError,
    UnicodeDecodeError,
)


@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    count: int
    serialization_format: str


def recording_name(path: str | Path) -> str:
    """A bag's recording id: the folder name, or the stem of a bare ``.mcap``."""
    path = Path(path)
    return path.stem if path.suffix == ".mcap" and not path.is_dir() else path.name


def _split_index(path: Path) -> tuple:
    # rosbag2 numbers split files name_0.mcap, name_1.mcap, ... ; sort 10 after 9
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name))


class Bag:
    """One recording. ``Bag(path)`` checks the layout; messages are read only on iteration."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metadata: dict[str, Any] | None = None
        self.storage = "mcap"  # or sqlite3 (metadata.yaml: storage_identifier)
        # file -> what was lost of a truncated MCAP (no summary or footer, e.g. the robot lost
        # power): its valid prefix, the chunks before the cut, is read as `mcap recover` would
        self.truncated: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            if self.path.suffix == ".db3":
                raise BagReadError(
                    f"{self.path}: a sqlite3 bag is read as its folder, with metadata.yaml: "
                    f"pass {self.path.parent}"
                )
            if self.path.suffix != ".mcap":
                raise BagReadError(f"{self.path}: not an .mcap file or a rosbag2 folder")
            self.files = [self.path]
        elif self.path.is_dir():
            self.files = self._folder_files()
        else:
            raise BagReadError(
                f"{self.path}: no such bag (expected a rosbag2 folder with "
                "metadata.yaml, or an .mcap file)"
            )
        self.topics = self._topics()

    def _folder_files(self) -> list[Path]:
        meta = self.path / "metadata.yaml"
        if not meta.exists():
            files = sorted(self.path.glob("*.mcap"), key=_split_index)
            if not files:
                raise BagReadError(f"{self.path}: neither metadata.yaml nor .mcap files")
            return files
        try:
            info = yaml.load(meta.read_text(), Loader=_YAML_LOADER)["rosbag2_bagfile_information"]
            rel = info["relative_file_paths"]
        except (yaml.YAMLError, KeyError, TypeError) as e:
            raise BagReadError(f"{meta}: not a rosbag2 metadata file ({e})") from None
        self.metadata = info
        self.storage = info.get("storage_identifier", "mcap")
        if self.storage not in STORAGES:
            raise BagReadError(
                f"{meta}: storage {self.storage!r}; fillsense reads {list(STORAGES)} bags "
                "(convert with `ros2 bag convert`)"
            )
        if info.get("compression_mode"):
            raise BagReadError(
                f"{meta}: file-compressed bags ({info['compression_mode']}) are "
                "not supported; decompress with `ros2 bag decompress`"
            )
        files = [self.path / Path(p).name for p in rel]
        missing = [str(p) for p in files if not p.exists()]
        if missing:
            raise BagReadError(f"{meta}: listed files are missing: {missing}")
        return files

    def _topics(self) -> dict[str, TopicInfo]:
        if self.metadata is not None:
            out = {}
            for t in self.metadata.get("topics_with_message_count", []):
                m = t["topic_metadata"]
                out[m["name"]] = TopicInfo(
                    m["name"],
                    m["type"],
                    int(t["message_count"]),
                    m.get("serialization_format", "cdr"),
                )
            return out
        out: dict[str, TopicInfo] = {}
        for path in self.files:
            with self._open(path) as f:
                summary = self._summary(make_reader(f))
                if summary is None:  # truncated: the topics of its valid prefix
                    for _, (schema, channel, _) in self.prefix(path, f):
                        prev = out.get(channel.topic)
                        out[channel.topic] = TopicInfo(
                            channel.topic,
                            schema.name if schema else "?",
                            (prev.count if prev else 0) + 1,
                            channel.message_encoding,
                        )
                    continue
                stats = summary.statistics.channel_message_counts if summary.statistics else {}
                for cid, ch in summary.channels.items():
                    schema = summary.schemas.get(ch.schema_id)
                    prev = out.get(ch.topic)
                    count = stats.get(cid, 0) + (prev.count if prev else 0)
                    out[ch.topic] = TopicInfo(
                        ch.topic, schema.name if schema else "?", count, ch.message_encoding
                    )
        return out

    def has_summary(self, path: Path) -> bool:
        """Whether the file has a readable summary; one without is read up to its cut."""
        with self._open(path) as f:
            return self._summary(make_reader(f)) is not None

    @staticmethod
    def _summary(reader):
        """The file's summary, or None where it has none or no readable footer (truncated)."""
        try:
            return reader.get_summary()
        except _MCAP_ERRORS:
            return None

    def prefix(self, path: Path, f) -> Iterator[tuple[int, tuple]]:
        """``(end offset, (schema, channel, message))`` of a file without a summary, read
        linearly up to the first record that is cut or damaged; what follows is the lost
        tail, recorded in ``self.truncated``. A file without one complete chunk is corrupt."""
        size = path.stat().st_size
        f.seek(0)
        valid, read = 0, 0
        try:
            for item in NonSeekingReader(f).iter_messages(log_time_order=False):
                valid, read = f.tell(), read + 1
                yield valid, item
        except _MCAP_ERRORS as e:
            why = f"{type(e).__name__}: {e}" if str(e) else "the file ends inside a record"
            if not read:
                raise BagReadError(
                    f"{path}: corrupt or truncated MCAP before its first complete chunk "
                    f"({why}); nothing can be recovered: re-copy the file"
                ) from None
            self.truncated[str(path)] = {
                "valid_bytes": valid,
                "lost_bytes": size - valid,
                "messages_read": read,
                "error": why,
            }
            return
        if valid < size and str(path) not in self.truncated:
            # no summary but the records end cleanly: a recording that was still going
            self.truncated[str(path)] = {
                "valid_bytes": valid,
                "lost_bytes": size - valid,
                "messages_read": read,
                "error": "no summary or footer",
            }

    def damage(self) -> list[str]:
        """One line per truncated file: what was read and what was lost."""
        lines = []
        for file, t in self.truncated.items():
            lost = t.get("lost_messages")
            what = (
                ", ".join(f"{n} on {topic}" for topic, n in lost.items() if n)
                if lost
                else "message count unknown (no metadata.yaml counts)"
            )
            lines.append(
                f"{file}: truncated MCAP ({t['error']}): read the valid prefix, "
                f"{t['valid_bytes']} bytes; lost the tail of {t['lost_bytes']} bytes "
                f"(messages: {what or 'none of the topics read'})"
            )
        return lines

    @staticmethod
    def _open(path: Path):
        try:
            return open(path, "rb")  # noqa: SIM115 - returned as a context manager
        except OSError as e:
            raise BagReadError(f"{path}: cannot open ({e.strerror})") from None

    @staticmethod
    def _corrupt(path: Path, err: Exception) -> BagReadError:
        return BagReadError(
            f"{path}: corrupt or truncated MCAP ({type(err).__name__}: {err}); "
            "re-copy the file, or try `mcap recover`"
        )

    def check_topics(self, topics: Iterable[str]) -> None:
        """Raise naming each wanted topic the bag lacks, or that is not CDR-encoded."""
        missing = [t for t in topics if t not in self.topics]
        if missing:
            raise MissingTopics(
                f"{self.path}: missing topic(s) {missing}; the bag has "
                f"{sorted(self.topics)} (fix the topic names in the data config)",
                missing,
                sorted(self.topics),
            )
        for t in topics:
            fmt = self.topics[t].serialization_format
            if fmt != "cdr":
                raise BagReadError(
                    f"{self.path}: topic {t} is serialized as {fmt!r}; fillsense "
                    "decodes cdr (the ROS 2 default rmw) only"
                )

    def messages(
        self, topics: Iterable[str], time_base: str = "header", lazy: Iterable[str] = ()
    ) -> Iterator[tuple[str, int, int, Any]]:
        """Yield ``(topic, time_ns, log_time_ns, message)`` in file order (rosbag2 writes in
        arrival order), files in order. ``time_base`` picks ``header`` (the message's
        header.stamp) or ``log``.
        Messages of ``lazy`` topics come as :class:`LazyMessage` (``.decode()`` on demand):
        a camera stream of which every n-th frame is used costs little to skip through."""
        if time_base not in TIME_BASES:
            raise BagReadError(f"time_base must be one of {TIME_BASES}, got {time_base!r}")
        topics, lazy = list(topics), set(lazy)
        self.check_topics(topics)
        counts: Counter = Counter()
        for path, records in self._sources(topics):  # an MCAP file, or a sqlite3 bag
            decoders: dict[int, tuple[Callable, bool]] = {}
            try:
                for schema, channel, msg in records:
                    counts[channel.topic] += 1
                    if channel.id not in decoders:
                        decoders[channel.id] = self._decoder(schema, path, channel)
                    decode, leading_header = decoders[channel.id]
                    if channel.topic in lazy:
                        message: Any = LazyMessage(msg.data, decode)
                        if time_base == "header" and leading_header:
                            yield channel.topic, peek_stamp(msg.data), msg.log_time, message
                            continue
                        decoded = message.decode()
                    else:
                        message = decoded = decode(msg.data)
                    t = (
                        msg.log_time
                        if time_base == "log"
                        else _header_time(decoded, path, channel.topic, msg.log_time)
                    )
                    yield channel.topic, t, msg.log_time, message
            except BagReadError:
                raise
            except _DECODE_ERRORS as e:
                raise self._corrupt(path, e) from None
        if self.truncated:
            # how many messages of each topic read were lost, where metadata.yaml counts them
            lost = {
                t: max(self.topics[t].count - counts[t], 0)
                for t in topics
                if self.metadata is not None
            }
            for t in self.truncated.values():
                if lost:
                    t["lost_messages"] = lost

    def rows(
        self,
        topics: Iterable[str],
        time_base: str = "header",
        keep: Mapping[str, Callable[[int], bool]] | None = None,
    ) -> dict[str, TopicRows]:
        """Every message of ``topics``, not decoded, per topic (:class:`TopicRows`); of a topic
        in ``keep``, only the bytes of the messages whose position in the topic the rule keeps.
        Summarized MCAP files are read chunk by chunk (``fillsense.bags.chunks``), the rest
        through :meth:`messages`; both give the same rows."""
        if time_base not in TIME_BASES:
            raise BagReadError(f"time_base must be one of {TIME_BASES}, got {time_base!r}")
        topics, keep = list(topics), dict(keep or {})
        self.check_topics(topics)
        out = {t: TopicRows() for t in topics}
        summaries = self._walkable_summaries()
        if summaries is None:
            for topic, t, log_time, msg in self.messages(topics, time_base, lazy=topics):
                out[topic].add(t, log_time, msg._data, msg._decode, keep.get(topic), self.path)
            for rows in out.values():
                rows.finish()
            return out
        for path, summary in zip(self.files, summaries, strict=True):
            wanted = {cid: ch for cid, ch in summary.channels.items() if ch.topic in out}
            decoders: dict[int, tuple[Callable, bool]] = {}
            try:
                for part in chunks.messages(path, summary, set(wanted)):
                    channel = wanted[part.channel]
                    if part.channel not in decoders:
                        schema = summary.schemas.get(channel.schema_id)
                        decoders[part.channel] = self._decoder(schema, path, channel)
                    decode, leading_header = decoders[part.channel]
                    if time_base == "log":
                        stamps = part.log_times.astype(np.int64)
                    elif leading_header:
                        stamps = part.header_stamps()
                    else:
                        stamps = np.array(
                            [
                                _header_time(
                                    decode(part.data(i)), path, channel.topic, int(log_time)
                                )
                                for i, log_time in enumerate(part.log_times)
                            ],
                            np.int64,
                        )
                    out[channel.topic].add_chunk(
                        part, stamps, decode, keep.get(channel.topic), path
                    )
            except BagReadError:
                raise
            except _DECODE_ERRORS as e:
                raise self._corrupt(path, e) from None
        for rows in out.values():
            rows.finish()
        return out

    def _walkable_summaries(self) -> list | None:
        """Each file's summary where every file's messages lie in chunks that
        ``fillsense.bags.chunks`` reads, one channel per topic; else None."""
        if self.storage != "mcap":
            return None
        summaries = []
        for path in self.files:
            with self._open(path) as f:
                summary = self._summary(make_reader(f))
            if not chunks.walkable(summary):
                return None
            topics = [ch.topic for ch in summary.channels.values()]
            if len(set(topics)) < len(topics):  # their messages interleave by offset
                return None
            summaries.append(summary)
        return summaries

    def _sources(self, topics: list[str]) -> Iterator[tuple[Path, Iterator[tuple]]]:
        """``(path, records)``: ``(schema, channel, message)`` of ``topics``, in the order
        they were written, per MCAP file (read up to its cut where truncated) or for the
        whole sqlite3 bag."""
        wanted = set(topics)
        if self.storage == "sqlite3":
            yield self.path, self._sqlite3_records(wanted)
            return
        for path in self.files:
            with self._open(path) as f:
                reader = make_reader(f)
                if self._summary(reader) is None:
                    yield (
                        path,
                        (item for _, item in self.prefix(path, f) if item[1].topic in wanted),
                    )
                else:
                    yield path, reader.iter_messages(topics=topics, log_time_order=False)

    def _sqlite3_records(self, wanted: set[str]) -> Iterator[tuple]:
        """A sqlite3 bag's messages through ``rosbags`` (no ROS install), as MCAP records:
        the same CDR bytes, the same decoders."""
        from mcap.records import Channel, Message, Schema
        from rosbags.rosbag2 import Reader, ReaderError

        try:
            with Reader(self.path) as reader:
                conns = [c for c in reader.connections if c.topic in wanted]
                schemas, channels = {}, {}
                for c in conns:
                    text = self._definition(c.msgtype, c.msgdef, c.topic)
                    schemas[c.id] = Schema(
                        id=c.id, name=c.msgtype, encoding="ros2msg", data=text.encode()
                    )
                    fmt = self.topics[c.topic].serialization_format
                    channels[c.id] = Channel(
                        id=c.id, topic=c.topic, message_encoding=fmt, metadata={}, schema_id=c.id
                    )
                for c, log_time, raw in reader.messages(connections=conns):
                    msg = Message(
                        channel_id=c.id,
                        log_time=log_time,
                        data=bytes(raw),
                        publish_time=log_time,
                        sequence=0,
                    )
                    yield schemas[c.id], channels[c.id], msg
        except ReaderError as e:
            raise BagReadError(f"{self.path}: cannot read the sqlite3 bag ({e})") from None

    def _definition(self, msgtype: str, msgdef: Any, topic: str) -> str:
        """The ros2msg text of ``msgtype``: the bag's own (rosbag2 stores it since Iron),
        else fillsense's (the types it writes), else the standard ROS 2 Humble types'."""
        text = getattr(msgdef, "data", msgdef) or ""
        if text.strip():
            return text
        from fillsense.bags import msgdefs

        try:
            return msgdefs.msgdef(msgtype)
        except KeyError:
            pass
        from rosbags.typesys import Stores, get_typestore

        try:
            return get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)[0]
        except Exception:  # noqa: BLE001 - rosbags raises several kinds for an unknown type
            raise BagReadError(
                f"{self.path}: topic {topic}: the bag does not carry the definition of "
                f"{msgtype} (ROS 2 Humble's sqlite3 bags store none) and it is not a standard "
                "type; record with ROS 2 Iron or later, or convert the bag to mcap with "
                "`ros2 bag convert`"
            ) from None

    @staticmethod
    def _decoder(schema, path: Path, channel) -> tuple[Callable, bool]:
        """The channel's decoder, and whether its messages start with a header."""
        topic = channel.topic
        if channel.message_encoding != "cdr":
            raise BagReadError(
                f"{path}: topic {topic} is encoded as "
                f"{channel.message_encoding!r}; fillsense decodes cdr only"
            )
        if schema is None or schema.encoding != "ros2msg":
            raise BagReadError(
                f"{path}: topic {topic} has no ros2msg schema "
                f"({getattr(schema, 'encoding', None)!r}); cannot decode it"
            )
        text = schema.data.decode()
        decode = fast_decoder(schema.name, text)
        if decode is None:
            decode = DecoderFactory().decoder_for("cdr", schema)
        return decode, has_leading_header(text)


def _header_time(decoded: Any, path: Path, topic: str, log_time: int) -> int:
    if not hasattr(decoded, "header") and hasattr(decoded, "transforms"):
        # a tf2_msgs/TFMessage has no header: its transforms' latest stamp (tf2 orders by
        # them; ingest/transforms.py times each transform by its own), or its log time
        stamps = [tr.header.stamp.sec * 1_000_000_000 + tr.header.stamp.nanosec
                  for tr in decoded.transforms]  # fmt: skip
        return max(stamps, default=log_time)
    try:
        stamp = decoded.header.stamp
    except AttributeError:
        raise BagReadError(
            f"{path}: topic {topic} has no header.stamp; use time_base: log for it"
        ) from None
    return stamp.sec * 1_000_000_000 + stamp.nanosec


@dataclass
class Segment:
    """Consecutive messages of one topic that one decoder reads (one file's schema)."""

    decode: Callable
    first: int  # the position of its first message in the topic
    raws: list[bytes]
    path: Path  # the file, named when a message does not decode

    def message(self, i: int) -> Any:
        """Message i decoded; a damaged one raises BagReadError naming the file."""
        try:
            return self.decode(self.raws[i])
        except _DECODE_ERRORS as e:
            raise Bag._corrupt(self.path, e) from None


@dataclass
class TopicRows:
    """One topic's messages in the bag's order, not decoded: each one's stamp (in the time
    base asked for) and log time, and its CDR bytes; of a topic read with a ``keep`` rule,
    only the kept messages' bytes, as :class:`LazyMessage`."""

    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    log_times: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    segments: list[Segment] = field(default_factory=list)
    kept: dict[int, LazyMessage] = field(default_factory=dict)
    _parts: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list, repr=False)
    _count: int = 0

    def add(self, t: int, log_time: int, data: bytes, decode: Callable, keep, path) -> None:
        """One message, as :meth:`Bag.messages` yields it."""
        self._parts.append((np.array([t], np.int64), np.array([log_time], np.int64)))
        self._take(decode, keep, 1, lambda _: bytes(data), path)

    def add_chunk(
        self, part: chunks.ChunkMessages, stamps: np.ndarray, decode, keep, path: Path
    ) -> None:
        """A chunk's messages of the topic."""
        self._parts.append((stamps, part.log_times.astype(np.int64)))
        self._take(decode, keep, len(stamps), part.data, path)

    def _take(self, decode: Callable, keep, n: int, data: Callable[[int], bytes], path) -> None:
        first, self._count = self._count, self._count + n
        if keep is not None:
            for i in range(n):
                if keep(first + i):
                    self.kept[first + i] = LazyMessage(data(i), decode)
            return
        if not self.segments or self.segments[-1].decode is not decode:
            self.segments.append(Segment(decode, first, [], path))
        self.segments[-1].raws.extend(data(i) for i in range(n))

    def finish(self) -> None:
        if self._parts:
            self.stamps = np.concatenate([t for t, _ in self._parts])
            self.log_times = np.concatenate([lt for _, lt in self._parts])
        self._parts = []


class LazyMessage:
    """A message not decoded yet."""

    __slots__ = ("_data", "_decode")

    def __init__(self, data: bytes, decode: Callable) -> None:
        self._data, self._decode = data, decode

    def decode(self) -> Any:
        return self._decode(self._data)

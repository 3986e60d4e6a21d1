"""A summarized MCAP file's messages read straight from its chunks: the file memory-mapped,
each chunk that holds a wanted channel decompressed whole, its messages found through the
chunk's message index (all at once, with numpy) or, without one, by walking its records'
length prefixes. Nothing is built per message: mcap's own reader builds a record object for
each, which cost ingestion more than the decompression. Files this does not cover (no
summary or chunk index: a truncated recording; a compression other than zstd, lz4 or none)
are read by mcap's reader (``Bag.messages``)."""

from __future__ import annotations

import logging
import mmap
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard

from fillsense.bags.fastcdr import stamp_fields

log = logging.getLogger(__name__)
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, compression
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, byte length of its entries
_RECORD = struct.Struct("<BQH")  # opcode, length, and a message's channel id
_U64 = struct.Struct("<Q")
_MESSAGE, _CHUNK, _MESSAGE_INDEX = 0x05, 0x06, 0x07
# a message record: opcode (1), length (8), channel (2), sequence (4), log and publish time (16)
_DATA_START = 31
COMPRESSIONS = ("zstd", "lz4", "")
_DONTNEED = getattr(mmap, "MADV_DONTNEED", None)  # Linux, macOS; not Windows


@dataclass(frozen=True)
class ChunkMessages:
    """One channel's messages in one chunk, in file order: ``records[starts[i]:ends[i]]`` is
    message i's data."""

    channel: int
    log_times: np.ndarray  # uint64
    starts: np.ndarray  # int64
    ends: np.ndarray
    records: memoryview  # the chunk's records, decompressed: valid until the next chunk

    def data(self, i: int) -> bytes:
        """Message i's data, copied."""
        return bytes(self.records[self.starts[i] : self.ends[i]])

    def header_stamps(self) -> np.ndarray:
        """Each message's header stamp (ns), for messages that start with a header: the int32
        seconds and uint32 nanoseconds after the 4-byte CDR encapsulation."""
        raw = np.frombuffer(self.records, np.uint8)
        if (self.ends - self.starts < 12).any():
            raise ValueError("a message is too short for a header stamp")
        sec, nanosec = stamp_fields(raw[self.starts[:, None] + np.arange(4, 12)])
        return sec.astype(np.int64) * 1_000_000_000 + nanosec


def walkable(summary) -> bool:
    """Whether the file's chunk index lists chunks this module can read (where a file has
    one, mcap's reader too reads its messages from the listed chunks only)."""
    return (
        summary is not None
        and bool(summary.chunk_indexes)
        and all(ci.compression in COMPRESSIONS for ci in summary.chunk_indexes)
    )


def messages(path: Path, summary, channels: set[int]) -> Iterator[ChunkMessages]:
    """Per chunk, in file order, the messages of each of ``channels`` it holds (a channel's
    messages of one chunk in their order). Raises ValueError, saying what is damaged, where
    a chunk or its index does not hold together."""
    # one buffer for every chunk's records: a fresh one per chunk costs a page fault per 4 KiB
    out = _Buffer()
    failure = None
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        dropped = 0
        try:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                indexed = set(ci.message_index_offsets)
                if indexed and not channels & indexed:
                    continue  # the chunk's index shows none of the wanted channels
                records = _records(mm, ci, out)
                parts = None
                if indexed:
                    try:
                        parts = _indexed(mm, ci, channels & indexed, records)
                    except (ValueError, IndexError, struct.error) as e:  # as mcap's reader
                        # reads every chunk: by its records
                        log.warning("%s: %s; its records read instead", path, e)
                if parts is None:
                    parts = _walked(records, channels, ci.chunk_start_offset)
                yield from parts
                # The pages read so far leave this process (the page cache keeps them): a
                # file read whole through the map would otherwise count whole in its memory.
                done = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
                done -= done % mmap.PAGESIZE
                if done > dropped and _DONTNEED is not None:
                    mm.madvise(_DONTNEED, dropped, done - dropped)
                    dropped = done
        except (ValueError, IndexError, struct.error, zstandard.ZstdError) as e:
            # raised once the map is closed: the traceback's frames hold views into it
            failure = ValueError(str(e) if type(e) is ValueError else f"{type(e).__name__}: {e}")
    if failure is not None:
        raise failure


class _Buffer:
    """A file's reading state: the chunks' records buffer and one zstd decompressor."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.zstd = zstandard.ZstdDecompressor()

    def view(self, size: int) -> memoryview:
        if len(self.data) < size:
            self.data = bytearray(size + size // 4)  # room for the next, slightly larger
        return memoryview(self.data)[:size]


def _records(mm: mmap.mmap, ci, out: _Buffer) -> memoryview:
    start = ci.chunk_start_offset
    head = _CHUNK_HEAD.unpack_from(mm, start)
    if head[0] != _CHUNK:
        raise ValueError(f"no chunk record at offset {start} (the chunk index points there)")
    pos = start + _CHUNK_HEAD.size
    compression = mm[pos : pos + head[6]].decode()
    pos += head[6]
    (records_len,) = _U64.unpack_from(mm, pos)
    pos += 8
    if pos + records_len > start + 9 + head[1]:
        raise ValueError(f"chunk at offset {start}: its records run past its end")
    size = head[4]
    with memoryview(mm) as whole:
        data = whole[pos : pos + records_len]
        try:
            if compression == "zstd":
                records = out.view(size)
                with out.zstd.stream_reader(data, read_size=len(data)) as r:
                    n = 0
                    while n < size and (k := r.readinto(records[n:])):
                        n += k
                    if n != size or r.read(1):
                        raise ValueError(f"chunk at offset {start}: not {size} bytes decompressed")
                return records
            if compression == "lz4":
                import lz4.frame  # mcap's own optional dependency, there when it reads lz4

                records = memoryview(lz4.frame.decompress(data))
            else:
                records = memoryview(bytes(data))  # a copy: no view may outlive the map
        finally:
            data.release()
    if len(records) != size:
        raise ValueError(f"chunk at offset {start}: {len(records)} bytes, {size} expected")
    return records


def _indexed(mm: mmap.mmap, ci, channels: set[int], records: memoryview) -> list[ChunkMessages]:
    """The channels' messages found by the chunk's message index, checked against the
    records they point to (ValueError where they do not match)."""
    raw = np.frombuffer(records, np.uint8)
    found = []
    for channel in sorted(channels):
        at = ci.message_index_offsets[channel]
        opcode, _, indexed_channel, size = _INDEX_HEAD.unpack_from(mm, at)
        if opcode != _MESSAGE_INDEX or indexed_channel != channel or size % 16:
            raise ValueError(f"no message index of channel {channel} at offset {at}")
        begin = at + _INDEX_HEAD.size
        entries = np.frombuffer(mm[begin : begin + size], "<u8").reshape(-1, 2)  # a copy
        offsets = np.sort(entries[:, 1].astype(np.int64))
        if len(offsets) == 0:
            continue
        if (np.diff(offsets) <= 0).any():
            raise ValueError(f"chunk at offset {ci.chunk_start_offset}: an index entry twice")
        if int(offsets[0]) < 0 or int(offsets[-1]) + _DATA_START > len(raw):
            raise ValueError(
                f"chunk at offset {ci.chunk_start_offset}: an index entry past its end"
            )
        head = np.ascontiguousarray(raw[offsets[:, None] + np.arange(_DATA_START)])
        length = head[:, 1:9].copy().view("<u8")[:, 0].astype(np.int64)
        ends = offsets + 9 + length
        ids = head[:, 9:11].copy().view("<u2")[:, 0]
        if (
            (head[:, 0] != _MESSAGE).any()
            or (ids != channel).any()
            or (length < _DATA_START - 9).any()
            or int(ends.max()) > len(raw)
        ):
            raise ValueError(
                f"chunk at offset {ci.chunk_start_offset}: its message index does not match "
                "its records"
            )
        log_times = head[:, 15:23].copy().view("<u8")[:, 0]
        found.append(ChunkMessages(channel, log_times, offsets + _DATA_START, ends, records))
    return found


def _walked(records: memoryview, channels: set[int], chunk_at: int) -> list[ChunkMessages]:
    """The channels' messages of a chunk, its records walked (no message index, or one that
    does not match them)."""
    found: dict[int, tuple[list[int], list[int], list[int]]] = {}
    at, end = 0, len(records)
    unpack = _RECORD.unpack_from
    while at < end:
        opcode, length, channel = unpack(records, at)
        nxt = at + 9 + length
        if nxt > end:
            raise ValueError(f"chunk at offset {chunk_at}: a record runs past the chunk's end")
        if opcode == _MESSAGE and channel in channels:
            times, starts, ends = found.setdefault(channel, ([], [], []))
            times.append(_U64.unpack_from(records, at + 15)[0])
            starts.append(at + _DATA_START)
            ends.append(nxt)
        at = nxt
    return [
        ChunkMessages(
            channel,
            np.array(times, np.uint64),
            np.array(starts, np.int64),
            np.array(ends, np.int64),
            records,
        )
        for channel, (times, starts, ends) in found.items()
    ]

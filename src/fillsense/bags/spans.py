"""When a bag's messages were logged: from the MCAP summaries, else rosbag2's metadata.yaml.
Nothing is decoded."""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from fillsense.bags.reader import Bag, BagReadError


def file_span(path: Path) -> tuple[int, int] | None:
    """(first, last) log time in one MCAP file from its summary statistics; None where the
    summary has no statistics. Raises BagReadError for a corrupt or truncated file."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except OSError as e:
        raise BagReadError(f"{path}: cannot open ({e.strerror})") from None
    except (McapError, struct.error, ValueError, EOFError) as e:
        raise BagReadError(
            f"{path}: corrupt or truncated MCAP ({type(e).__name__}: {e}); "
            "re-copy the file, or try `mcap recover`"
        ) from None
    if summary is None:
        raise BagReadError(
            f"{path}: MCAP file has no summary (truncated or still being recorded); "
            "run `mcap recover` on it"
        )
    st = summary.statistics
    if st is None or not st.message_count:
        return None
    return st.message_start_time, st.message_end_time


def metadata_span(bag: Bag) -> tuple[int, int] | None:
    meta = bag.metadata or {}
    try:
        start = int(meta["starting_time"]["nanoseconds_since_epoch"])
        return start, start + int(meta["duration"]["nanoseconds"])
    except (KeyError, TypeError, ValueError):
        return None


def log_span(bag: Bag) -> tuple[int, int] | None:
    """(first, last) log time of the bag: the MCAP summaries of all its files (they hold the
    times messages were logged; rosbag2's metadata.yaml has been seen to hold only the last
    split file's), else metadata.yaml. Raises BagReadError for a corrupt or truncated file."""
    mcaps = bag.files if bag.storage == "mcap" else []  # sqlite3: metadata.yaml's span
    spans = [s for s in (file_span(p) for p in mcaps) if s is not None]
    if spans:
        return min(s[0] for s in spans), max(s[1] for s in spans)
    return metadata_span(bag)

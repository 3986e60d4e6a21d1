"""The sample cache's format (``ingest.cache`` writes it; the DataModule, the ingest app's
summary and the benchmarks read it). The standard library only.

A cache (``data.cache_dir``)::

    <key>/meta.json          what it holds: its key, format, samples, classes, senses and
                             their dims, the ingestion settings, each recording's statistics
                             and the recordings left out as bad (written last: it is complete)
    <key>/index.csv          one row per sample (``INDEX_COLUMNS``, then ``stamp_column``)
    <key>/<sense>.npy        each sense's samples, row by row (``array_file``)
    shards/                  the per-recording shards the caches are assembled from
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

META = "meta.json"
INDEX = "index.csv"
SHARDS = "shards"  # a folder of cache_dir

# index.csv's columns, in order, then each sense's own stamp (``stamp_column``).
COL_ROW = "index"  # the sample's row in the arrays
COL_RECORDING = "recording"  # its recording (a lift)
COL_STAMP = "stamp_ns"  # its lead stamp: the time the sample is at
COL_LABEL = "label"  # its class's name
COL_LABEL_INDEX = "label_index"  # its class's place in meta.json's class_names
INDEX_COLUMNS = (COL_ROW, COL_RECORDING, COL_STAMP, COL_LABEL, COL_LABEL_INDEX)


def stamp_column(sense: str) -> str:
    """index.csv's column of the stamp of a sample's ``sense`` (its message's)."""
    return f"stamp_{sense}"


def array_file(sense: str) -> str:
    """The file of ``sense``'s samples in a cache's folder."""
    return f"{sense}.npy"


def read_meta(cache: Path) -> dict[str, Any]:
    """A cache's meta.json."""
    return json.loads((Path(cache) / META).read_text())


def read_index(cache: Path) -> list[dict[str, str]]:
    """A cache's index.csv, a dict per row by column."""
    with open(Path(cache) / INDEX, newline="") as f:
        return list(csv.DictReader(f))

"""A split's name in the report's tables and figures, and the order the report lists splits
in (``scan.split_name`` makes the names)."""

from __future__ import annotations

from collections.abc import Iterable

from fillsense.rundir.scan import rank

PROTOCOLS = {
    "sample": "paper protocol (split=sample)",
    "recording": "lifts held out (split=recording)",
}


def protocol(split: str) -> str:
    """A split's name in the tables: what it holds out, and its folds (``scan.split_name``)."""
    base, _, folds = split.partition(", ")
    if base in PROTOCOLS:
        label = PROTOCOLS[base]
    elif base.startswith("group="):
        column = base.removeprefix("group=")
        label = f"whole {column}s held out (split=group, group={column})"
    else:
        label = f"split={base}"
    return label + (f", {folds}" if folds else "")


def unseen(split: str) -> bool:
    """A split that holds out groups coarser than lifts (containers, instances, sessions)."""
    return split.startswith("group=") and not split.startswith("group=recording")


def in_report_order(splits: Iterable[str]) -> list[str]:
    """The distinct splits, the paper's protocol first, then lifts held out, then the rest."""
    return sorted(set(splits), key=lambda s: (rank(s, PROTOCOLS), s))

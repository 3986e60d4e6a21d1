"""A split's name in the report's tables and figures, and the order the report lists splits
in, from the split's fields (``scan.RunSplit``: method, group, folds)."""

from __future__ import annotations

from collections.abc import Iterable

from fillsense.rundir.scan import RunSplit, rank

PROTOCOLS = {
    "sample": "paper protocol (split=sample)",
    "recording": "lifts held out (split=recording)",
}
SAMPLE, RECORDING = RunSplit("sample"), RunSplit("recording")


def protocol(split: RunSplit) -> str:
    """A split's name in the tables: what it holds out, and its folds."""
    if split.method in PROTOCOLS:
        label = PROTOCOLS[split.method]
    elif split.method == "group":
        label = f"whole {split.group}s held out (split=group, group={split.group})"
    else:
        label = f"split={split.method}"
    return label + (f", {split.folds} folds" if split.folds else "")


def unseen(split: RunSplit) -> bool:
    """A split that holds out groups coarser than lifts (containers, instances, sessions)."""
    return split.method == "group" and split.group != "recording"


def in_report_order(splits: Iterable[RunSplit]) -> list[RunSplit]:
    """The distinct splits, the paper's protocol first, then lifts held out, then the rest
    (by name; k-fold splits among the rest)."""
    return sorted(set(splits), key=lambda s: (rank(s.name, PROTOCOLS), s.name))

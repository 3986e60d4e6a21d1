"""Each topic's ROS message type (``pkg/msg/Type``), which a consumer that subscribes to the
topics needs (the ROS 2 node, ``examples/ros2_node.py``). The bags' schemas say it: export
reads them from a recording of the run's dataset into the sidecar (``message_types``). A run
records none (its files, and its cache key, hold no types), so for a run the same recording
is read when the types are asked for."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from fillsense.bags.reader import Bag, BagReadError

log = logging.getLogger(__name__)


class MessageTypesError(ValueError):
    """A topic whose message type is not known; says where it could come from."""


def recorded_types(dataset: Path, topics: Iterable[str], who: str) -> dict[str, str]:
    """Each of ``topics``'s type in the first recording of ``dataset`` (in name order) that
    has all of them (the metadata or summary of a bag: no message is read)."""
    topics = list(topics)
    types = dataset_types(dataset, topics, who)
    return {t: types[t] for t in topics}


def dataset_types(dataset: Path, topics: Iterable[str], who: str) -> dict[str, str]:
    """Every topic's type in the first recording of ``dataset`` that has each of ``topics``."""
    root = Path(dataset) / "recordings"
    if not root.is_dir():
        raise MessageTypesError(
            f"{who}: its dataset {dataset} has no recordings/ folder, whose bags say each "
            "topic's message type; export the run where its dataset is "
            "(python -m fillsense.export RUN --out DIR: the sidecar keeps them) and use the export"
        )
    wanted = set(topics)
    for rec in sorted(root.iterdir()):
        try:
            found = {t: info.type for t, info in Bag(rec).topics.items() if info.type != "?"}
        except BagReadError:
            continue  # a damaged recording: the next may carry them
        if wanted <= set(found):
            return dict(sorted(found.items()))
    raise MessageTypesError(
        f"{who}: no recording under {root} has all of the topics {sorted(wanted)}, so their "
        "message types are unknown; check the data config's topics with "
        f"python -m fillsense.inspect {dataset}"
    )


def for_sidecar(data: Mapping[str, Any], topics: Iterable[str]) -> dict[str, str]:
    """The sidecar's ``message_types``: every topic of the dataset's first recording that has
    those the model reads; none (with a warning) where its bags are not here."""
    try:
        return dataset_types(Path(str(data["dataset_dir"])), topics, "export")
    except MessageTypesError as e:
        log.warning("%s. The sidecar records no message types: a ROS node cannot use it", e)
        return {}


def sidecar_types(info: Mapping[str, Any], topics: Iterable[str], folder: Path) -> dict[str, str]:
    """Each of ``topics``'s type as an export's sidecar records it."""
    types = info.get("message_types") or {}
    if missing := [t for t in topics if t not in types]:
        raise MessageTypesError(
            f"{folder}/model.json records no message type of {missing}: export the run again "
            f"(python -m fillsense.export RUN --out {folder}) where its dataset's bags are, "
            "and the sidecar keeps each topic's type"
        )
    return {t: types[t] for t in topics}

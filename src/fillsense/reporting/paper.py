"""The paper's reference figures (its Table 1) and the task and method they were measured on."""

from __future__ import annotations

from typing import Any

from fillsense.rundir.scan import config_matches

# Table 1 of the paper: validation accuracy over ten runs (mean, std) in %, by strategy, each
# with the config it was measured under (``when``: dotted keys of a run's config, old runs'
# names read too, formats.legacy_keys): a group is set beside the paper's figure only where its
# config matches. Mid fusion is the paper's with in-sample stacking (cross_fit is not what
# the paper measured).
PAPER: dict[str, dict[str, Any]] = {
    "tactile": {"figure": (74.9, 2.2)},
    "proprio": {"figure": (43.3, 1.4)},
    "vision": {"figure": (60.9, 8.2)},
    "hard_vote": {"figure": (65.4, 5.8)},
    "soft_vote": {"figure": (83.5, 4.9)},
    "mid_fusion": {"figure": (90.6, 3.7), "when": {"stacking.method": "in_sample"}},
    "sensor_fusion": {"figure": (82.8, 6.8)},
}
# The paper's senses: its fusions fuse all three (conf/data/simulated.yaml keeps the names).
PAPER_SENSES = ("vision", "tactile", "proprio")
# The paper's seven classes (conf/data/simulated.yaml): Table 1 is beside runs of these only.
PAPER_CLASSES = (
    "bottle_empty",
    "bottle_half",
    "bottle_full",
    "spam_empty",
    "spam_full",
    "can_empty",
    "can_full",
)


def paper_figure(
    strategy: str, modalities: list[str], flat: dict, class_names: list[str]
) -> tuple[float, float] | None:
    """The paper's number, where the run is the paper's task (its seven classes) and method:
    fusions of all three senses, under the config of the paper's figure (``PAPER``)."""
    if set(class_names) != set(PAPER_CLASSES) or len(class_names) != len(PAPER_CLASSES):
        return None
    fusion = len(modalities) > 1
    if fusion and sorted(modalities) != sorted(PAPER_SENSES):
        return None
    paper = PAPER.get(strategy)
    if paper is None or not config_matches(flat, paper.get("when", {})):
        return None
    return paper["figure"]

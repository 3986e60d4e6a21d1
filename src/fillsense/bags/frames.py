"""Which camera frames are used: the one rule of ingestion, export_frames and the simulator.

A frame's index is its rank by header stamp, frames with equal stamps in the order the bag
yields them (a stable sort); the frames whose index is a multiple of ``every_nth`` are used.
Where stamps never go back, a frame's index is its position in the bag."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def every_nth_frame(stamps: Sequence[int] | np.ndarray, every_nth: int) -> dict[int, int]:
    """``{position in the bag: frame index}`` of the used frames, in frame-index order;
    ``stamps`` are the camera messages' header stamps in the order the bag yields them."""
    if not isinstance(every_nth, int | np.integer) or every_nth < 1:
        raise ValueError(f"every_nth must be an integer >= 1, got {every_nth!r}")
    order = np.argsort(np.asarray(stamps, np.int64), kind="stable")
    return {int(order[i]): i for i in range(0, len(order), every_nth)}

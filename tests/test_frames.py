"""The one rule for which camera frames are used (ingest, export_frames, the simulator)."""

from __future__ import annotations

import pytest

from fillsense.bags.frames import every_nth_frame


def test_frames_are_ranked_by_stamp():
    assert every_nth_frame([30, 10, 20, 40, 0], 2) == {4: 0, 2: 2, 3: 4}
    assert list(every_nth_frame([30, 10, 20, 40, 0], 2)) == [4, 2, 3]  # in frame-index order
    assert every_nth_frame([], 10) == {}


def test_monotonic_stamps_pick_by_position():
    assert every_nth_frame(list(range(0, 250, 10)), 10) == {0: 0, 10: 10, 20: 20}


def test_equal_stamps_keep_bag_order_and_each_counts():
    # positions 1 and 2 share a stamp: 1 ranks first, and both count towards every_nth
    assert every_nth_frame([0, 5, 5, 9, 12], 2) == {0: 0, 2: 2, 4: 4}
    assert every_nth_frame([7, 7, 7], 1) == {0: 0, 1: 1, 2: 2}
    assert every_nth_frame([9, 5, 5], 2) == {1: 0, 0: 2}


def test_every_nth_must_be_positive():
    with pytest.raises(ValueError, match="every_nth must be an integer >= 1"):
        every_nth_frame([1, 2], 0)

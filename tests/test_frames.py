"""The one rule for which camera frames are used (ingest, export_frames, the simulator)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import data_config
from fillsense.bags import BagWriter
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


# Stamps in bag order: two steps back (20 -> 10, 80 -> 70) and two ties (10, 50).
STAMPS = [0, 20, 10, 10, 30, 40, 50, 50, 60, 80, 70, 90]
PICKED = [0, 3, 4, 6, 8, 9]  # bag positions of frame indices 0, 2, 4, ... (every_nth 2)


def _camera_bag(path: Path) -> None:
    """Raw 40 x 30 frames, frame at bag position p a flat grey of 10 p + 5."""
    with BagWriter(path) as w:
        w.add_topic("/cam", "sensor_msgs/msg/Image")
        for pos, ms in enumerate(STAMPS):
            ns = 10**18 + ms * 10**6
            w.write(
                "/cam",
                {
                    "header": {
                        "stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9},
                        "frame_id": "",
                    },
                    "height": 30,
                    "width": 40,
                    "encoding": "rgb8",
                    "is_bigendian": 0,
                    "step": 120,
                    "data": np.full((30, 40, 3), 10 * pos + 5, np.uint8).tobytes(),
                },
                log_time_ns=2 * 10**18 + pos,
            )


def test_ingestion_and_export_use_the_same_frames(tmp_path: Path):
    from fillsense.apps.export_frames import export_frames
    from fillsense.ingest import ingest_settings, parse_data_config
    from fillsense.ingest.annotations import FixedBox
    from fillsense.ingest.recording import ingest_recording

    assert list(every_nth_frame(STAMPS, 2)) == PICKED
    _camera_bag(tmp_path / "bag")
    cfg = data_config(tmp_path, tmp_path)
    cfg |= {
        "modalities": ["vision"],
        "streams": {
            "vision": {"type": "image", "topic": "/cam", "every_nth": 2, "annotations": "-"}
        },
        "held": cfg["held"] | {"method": "none"},
        "preprocess": cfg["preprocess"] | {"image_size": 8, "margin": 0.0, "invert": False},
    }
    s = ingest_settings(parse_data_config(cfg))
    box = FixedBox([0, 0, 40, 30], (40, 30))
    arrays, stats = ingest_recording(tmp_path / "bag", "bag", None, {"vision": box}, s)
    assert any("camera stamps are not monotonic" in w for w in stats["warnings"])
    expected = [10**18 + STAMPS[p] * 10**6 for p in PICKED]
    assert arrays["lead_ns"].tolist() == expected
    # which frame of a tie: its grey level says its bag position
    assert arrays["vision"].reshape(len(PICKED), -1).mean(1).round().tolist() == [
        10 * p + 5 for p in PICKED
    ]
    coco = export_frames([tmp_path / "bag"], tmp_path / "out", topic="/cam", every_nth=2, log=print)
    assert [im["stamp_ns"] for im in coco["images"]] == expected
    assert [im["frame_index"] for im in coco["images"]] == [0, 2, 4, 6, 8, 10]

"""python -m fillsense.export_frames: the frames ingestion uses, as JPEG, with a COCO file that
agrees with the simulator's own annotations; clear errors."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from conftest import FIXTURES, run_cli
from fillsense.apps.export_frames import export_frames
from fillsense.bags import BagWriter
from fillsense.bags.reader import Bag

CAMERA = "/head_camera/color/image_raw/compressed"
REC = "rec_0002"


def header_stamps(bag_path) -> list[int]:
    return [t for _, t, _, _ in Bag(bag_path).messages([CAMERA], time_base="header")]


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "out"
    bag = tiny_dataset / "recordings" / REC
    proc = run_cli("fillsense.export_frames", str(bag), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return bag, out, proc


def test_every_tenth_frame_in_header_stamp_order(exported):
    bag, out, proc = exported
    n = Bag(bag).topics[CAMERA].count
    files = sorted((out / "images" / REC).glob("*.jpg"))
    assert len(files) == math.ceil(n / 10)
    assert f"{REC}: {len(files)} frames written" in proc.stdout
    stamps = sorted(header_stamps(bag))
    assert len(stamps) == n
    assert sorted(int(f.stem) for f in files) == stamps[::10]
    assert not list(out.rglob(".*"))  # no temporary files left


def test_jpegs_decode_at_the_camera_size(exported, tiny_dataset):
    bag, out, _ = exported
    width, height = json.loads((tiny_dataset / "dataset.json").read_text())["image_size"]
    first = next(Bag(bag).messages([CAMERA]))[3]
    for f in (out / "images" / REC).glob("*.jpg"):
        img = cv2.imread(str(f))
        assert img is not None and img.shape == (height, width, 3)
    # the recorded JPEG bytes are written as they are
    assert (out / "images" / REC / f"{min(header_stamps(bag))}.jpg").read_bytes() == bytes(
        first.data
    )


def test_coco_file(exported, tiny_dataset):
    bag, out, _ = exported
    coco = json.loads((out / "annotations.json").read_text())
    assert coco["annotations"] == []
    assert [c["name"] for c in coco["categories"]] == ["bottle", "spam", "can"]
    stamps = sorted(header_stamps(bag))
    images = coco["images"]
    assert [im["stamp_ns"] for im in images] == stamps[::10]
    assert [im["frame_index"] for im in images] == list(range(0, len(stamps), 10))
    assert [im["id"] for im in images] == list(range(1, len(images) + 1))
    for im in images:
        assert im["recording"] == REC
        assert im["file_name"] == f"{REC}/{im['stamp_ns']}.jpg"
        assert (out / "images" / im["file_name"]).is_file()
        assert (im["width"], im["height"]) == tuple(
            json.loads((tiny_dataset / "dataset.json").read_text())["image_size"]
        )

    # The simulator's annotated frames (index % 10 == 0 near the held phase) are all exported,
    # under the same file name and frame index.
    ours = {im["file_name"]: im for im in images}
    sim = [
        im
        for im in json.loads((tiny_dataset / "annotations.json").read_text())["images"]
        if im["recording"] == REC
    ]
    assert sim
    for im in sim:
        assert im["file_name"] in ours
        assert ours[im["file_name"]]["stamp_ns"] == im["stamp_ns"]
        assert ours[im["file_name"]]["frame_index"] == im["frame_index"]
        assert (ours[im["file_name"]]["width"], ours[im["file_name"]]["height"]) == (
            im["width"],
            im["height"],
        )


def test_missing_topic(tiny_dataset, tmp_path):
    bag = tiny_dataset / "recordings" / REC
    proc = run_cli(
        "fillsense.export_frames", str(bag), "--out", str(tmp_path / "o"), "--topic", "/nope"
    )
    assert proc.returncode == 2
    assert "/nope" in proc.stderr and str(bag) in proc.stderr
    assert not (tmp_path / "o" / "annotations.json").exists()


def test_unreadable_bag_and_unwritable_out(tiny_dataset, tmp_path, capsys):
    from fillsense.apps.export_frames import main

    good = tiny_dataset / "recordings" / REC
    cut = tmp_path / "cut.mcap"
    data = (good / f"{REC}_0.mcap").read_bytes()
    cut.write_bytes(data[:3000])  # cut inside its first chunk (a later cut: its prefix is read)
    assert main([str(good), str(cut), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "cut.mcap" in err and "corrupt or truncated" in err
    assert not (tmp_path / "o" / "images").exists()  # checked before anything is written

    assert main([str(FIXTURES / "rosbag2" / "talker"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "talker" in err and CAMERA in err

    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([str(good), "--out", str(blocker / "out")]) == 2
    assert f"--out {blocker / 'out'}: cannot write" in capsys.readouterr().err


def test_window_and_every_nth(tiny_dataset, tmp_path):
    bag = tiny_dataset / "recordings" / REC
    start = Bag(bag).metadata["starting_time"]["nanoseconds_since_epoch"]
    coco = export_frames(
        [bag], tmp_path, topic=CAMERA, every_nth=7, start_s=2.0, end_s=4.0, log=lambda s: None
    )
    stamps = sorted(header_stamps(bag))
    want = [
        (i, t)
        for i, t in enumerate(stamps)
        if i % 7 == 0 and start + 2e9 <= t <= start + 4e9  # indices count the whole stream
    ]
    assert [(im["frame_index"], im["stamp_ns"]) for im in coco["images"]] == want
    assert len(list((tmp_path / "images" / REC).glob("*.jpg"))) == len(want)


def test_raw_images_out_of_order_and_merging(tmp_path):
    """Raw Image frames whose log order differs from their header stamps: frame indices
    follow the stamps; raw frames are encoded as JPEG; a second export merges."""
    rng = np.random.default_rng(0)
    stamps = np.sort(rng.integers(1_000_000_000, 2_000_000_000, 25))
    log_order = rng.permutation(25)
    bag_dir = tmp_path / "cam"
    with BagWriter(bag_dir) as w:
        w.add_topic("/cam", "sensor_msgs/msg/Image")
        for k, i in enumerate(log_order):
            img = np.full((30, 40, 3), i * 10, np.uint8)  # frame i is grey level 10 i
            w.write(
                "/cam",
                {
                    "header": {
                        "stamp": {
                            "sec": int(stamps[i] // 10**9),
                            "nanosec": int(stamps[i] % 10**9),
                        },
                        "frame_id": "cam",
                    },
                    "height": 30,
                    "width": 40,
                    "encoding": "rgb8",
                    "is_bigendian": 0,
                    "step": 120,
                    "data": img.tobytes(),
                },
                log_time_ns=3_000_000_000 + k,
            )
    out = tmp_path / "out"
    coco = export_frames([bag_dir], out, topic="/cam", every_nth=10, log=lambda s: None)
    assert [im["stamp_ns"] for im in coco["images"]] == [int(stamps[i]) for i in (0, 10, 20)]
    for im in coco["images"]:
        img = cv2.imread(str(out / "images" / im["file_name"]))
        assert img.shape == (30, 40, 3) and (im["width"], im["height"]) == (40, 30)
        assert abs(int(img.mean()) - 10 * im["frame_index"]) <= 2

    # Re-export with another n: this recording's images are replaced, others kept.
    other = json.loads((out / "annotations.json").read_text())
    other["images"] = [{**im, "recording": "elsewhere"} for im in other["images"]]
    (out / "annotations.json").write_text(json.dumps(other))
    coco = export_frames([bag_dir], out, topic="/cam", every_nth=20, log=lambda s: None)
    mine = [im for im in coco["images"] if im["recording"] == "cam"]
    assert [im["frame_index"] for im in mine] == [0, 20]
    assert sum(im["recording"] == "elsewhere" for im in coco["images"]) == 3
    assert sorted(int(p.stem) for p in (out / "images" / "cam").glob("*.jpg")) == [
        int(stamps[0]),
        int(stamps[20]),
    ]
    assert json.loads((out / "annotations.json").read_text()) == coco

"""Ingestion: held phase, synchronisation, boxes, the cache and bad input."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from conftest import FIXTURES, data_config
from fillsense.bags import BagWriter
from fillsense.bags.reader import Bag, BagReadError
from fillsense.ingest import (
    DataConfigError,
    IngestError,
    ingest,
    ingest_settings,
    parse_data_config,
)
from fillsense.ingest import cache as cache_module
from fillsense.ingest.annotations import Boxes
from fillsense.ingest.held import force_windows
from fillsense.ingest.images import reduction_for, square_crop
from fillsense.ingest.recording import Alignment, ingest_recording
from fillsense.ingest.sync import match_nearest
from fillsense.utils import pools


def _manifest(ds: Path) -> list[dict]:
    with open(ds / "manifest.csv") as f:
        return list(csv.DictReader(f))


def _copy_dataset(src: Path, dst: Path, recordings: list[str] | None = None) -> Path:
    """A dataset folder with some of ``src``'s recordings (bags symlinked: cheap)."""
    rows = [r for r in _manifest(src) if recordings is None or r["recording"] in recordings]
    (dst / "recordings").mkdir(parents=True)
    for r in rows:
        (dst / "recordings" / r["recording"]).symlink_to(src / "recordings" / r["recording"])
    with open(dst / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    shutil.copy(src / "annotations.json", dst / "annotations.json")
    return dst


# --------------------------------------------------------------------------- pieces


def test_match_nearest_uses_each_partner_once_and_respects_slop():
    lead = np.array([100, 110, 300, 1000])
    other = np.array([104, 290, 305, 2000])
    j = match_nearest(lead, other, slop_ns=20)
    # 100 and 110 both want 104: the closer (100) gets it, 110 has no other partner in slop
    assert j.tolist() == [0, -1, 2, -1]


def test_alignment_filters_the_lead_and_its_partners_together():
    a = Alignment(np.array([10, 20, 30, 40]), np.array([0, 2, 3]), {})
    a = a.paired(("tactile", "/t"), np.array([5, 6, 7]))
    b = a.keep(np.array([True, False, True])).paired(("proprio", "/j"), np.array([1, 2]))
    assert b.lead.tolist() == [0, 3] and b.stamps.tolist() == [10, 40]
    assert b.partners[("tactile", "/t")].tolist() == [5, 7]
    assert b.partners[("proprio", "/j")].tolist() == [1, 2]
    assert a.lead.tolist() == [0, 2, 3] and list(a.partners) == [("tactile", "/t")]


def test_force_held_windows_match_the_ground_truth(tiny_cache_cfg: dict, tiny_dataset: Path):
    s = ingest_settings(parse_data_config(tiny_cache_cfg))
    src = s.sources["tactile"][0]
    ious = []
    for row in _manifest(tiny_dataset):
        t, v = [], []
        for _, ts, _, msg in Bag(tiny_dataset / "recordings" / row["recording"]).messages(
            [src.topic]
        ):
            if len(msg.data) == 5:
                t.append(ts)
                v.append(src.extract(msg))
        windows = force_windows(np.array(t), np.array(v), s.held)
        a0, a1 = int(row["held_start_ns"]), int(row["held_end_ns"])
        inter = sum(max(0, min(b1, a1) - max(b0, a0)) for b0, b1 in windows)
        union = (a1 - a0) + sum(b1 - b0 for b0, b1 in windows) - inter
        ious.append(inter / union)
    print(
        f"force held window vs ground truth: mean IoU {np.mean(ious):.4f}, min {np.min(ious):.4f}"
    )
    assert np.mean(ious) >= 0.95 and np.min(ious) > 0.9


def test_square_crop_is_clamped_and_decode_reduction_keeps_resolution():
    assert square_crop((10, 10, 20, 40), 640, 360, 0.25) == (0, 0, 60)  # pushed inside
    assert square_crop((600, 300, 30, 50), 640, 360, 0.0) == (590, 300, 50)
    assert square_crop((0, 0, 600, 500), 640, 360, 0.5)[2] == 360  # image-sized
    assert reduction_for(300, 64, compressed=True) == 4
    assert reduction_for(100, 64, compressed=True) == 1
    assert reduction_for(300, 64, compressed=False) == 1


def test_boxes_interpolate_between_annotated_frames(tmp_path: Path):
    coco = {
        "images": [
            {"id": 1, "file_name": "r/1000.jpg", "width": 100, "height": 50},
            {"id": 2, "file_name": "frames/r/3000.jpg", "width": 100, "height": 50},
        ],
        "annotations": [
            {"id": 1, "image_id": 1, "bbox": [0, 0, 10, 10]},
            {"id": 2, "image_id": 2, "bbox": [20, 10, 30, 10]},
        ],
        "categories": [{"id": 1, "name": "bottle"}],
    }
    (tmp_path / "a.json").write_text(json.dumps(coco))
    boxes = Boxes.load(tmp_path / "a.json")
    assert boxes.lookup("r", 1000, 0) == (0, 0, 10, 10)
    assert boxes.lookup("r", 2000, 1500) == (10, 5, 20, 10)
    assert boxes.lookup("r", 2000, 500) is None  # neighbours too far
    assert boxes.lookup("r", 4000, 5000) is None  # nothing after it
    assert boxes.lookup("other", 1000, 5000) is None


# --------------------------------------------------------------------------- the cache


def test_cache_contents_follow_the_config(tiny_cache_cfg: dict):
    s = ingest_settings(parse_data_config(tiny_cache_cfg))
    cache = ingest(s, progress=False)
    meta = json.loads((cache / "meta.json").read_text())
    assert meta["dims"] == {"vision": [64, 64, 3], "tactile": [15], "proprio": [69]}
    vision = np.load(cache / "vision.npy", mmap_mode="r")
    tactile = np.load(cache / "tactile.npy", mmap_mode="r")
    assert vision.dtype == np.uint8 and tactile.dtype == np.float32
    assert len(vision) == len(tactile) == meta["samples"] > 14 * 8
    with open(cache / "index.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "index",
        "recording",
        "stamp_ns",
        "label",
        "label_index",
        "stamp_vision",
        "stamp_tactile",
        "stamp_proprio",
    ]
    for r in rows:
        lead = int(r["stamp_ns"])
        assert abs(int(r["stamp_tactile"]) - lead) <= 40e6
        assert abs(int(r["stamp_proprio"]) - lead) <= 40e6
    # every 10th camera frame, held only: neighbouring samples are >= 1/3 s apart
    by_rec = {}
    for r in rows:
        by_rec.setdefault(r["recording"], []).append(int(r["stamp_ns"]))
    gaps = np.concatenate([np.diff(v) for v in by_rec.values()])
    assert gaps.min() > 0.3e9
    # the dropped messages are counted, per recording
    dropped = [st["dropped"] for st in meta["recordings"].values()]
    assert all(d.get("not held", 0) > 0 for d in dropped)


def test_second_run_reuses_and_a_changed_option_rebuilds(tiny_cache_cfg: dict):
    s = ingest_settings(parse_data_config(tiny_cache_cfg))
    cache = ingest(s, progress=False)
    mtime = (cache / "meta.json").stat().st_mtime_ns
    assert ingest(s, progress=False) == cache
    assert (cache / "meta.json").stat().st_mtime_ns == mtime
    other = ingest_settings(
        parse_data_config(
            tiny_cache_cfg | {"preprocess": tiny_cache_cfg["preprocess"] | {"invert": False}}
        )
    )
    cache2 = ingest(other, progress=False)
    assert cache2 != cache
    a = np.load(cache / "vision.npy", mmap_mode="r")
    b = np.load(cache2 / "vision.npy", mmap_mode="r")
    assert np.array_equal(a[:5], 255 - b[:5])


def _files(cache: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir())}


def test_worker_processes_build_the_cache_that_one_process_builds(
    tiny_dataset: Path, tmp_path: Path, monkeypatch
):
    """Two processes give one process's cache, file for file: forked (Linux), from a process
    whose OpenCV thread pool has run (a child forked beside a running pool hangs in its
    first OpenCV call, so this would time out), and spawned by loky (other platforms)."""
    ds, _ = _subset(tiny_dataset, tmp_path / "ds")

    def settings(name: str, workers: int):
        cfg = data_config(ds, tmp_path / name, [f"data.ingest_workers={workers}"])
        return ingest_settings(parse_data_config(cfg))

    one = _files(ingest(settings("one", 1), progress=False))
    code = textwrap.dedent(
        f"""
        import cv2, numpy as np
        cv2.setNumThreads(4)  # a pool of threads on a machine of any size
        for _ in range(3):
            cv2.GaussianBlur(np.zeros((1000, 1500, 3), np.uint8), (9, 9), 0)
        from fillsense.ingest import ingest, ingest_settings, parse_data_config
        from fillsense.utils.compose import data_config
        cfg = data_config({str(ds)!r}, {str(tmp_path / "forked")!r}, ["data.ingest_workers=2"])
        print(ingest(ingest_settings(parse_data_config(cfg)), progress=False))
        """
    )
    # its own process group: a hung worker is killed with it, not left behind
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("an ingestion with forked workers hung after OpenCV's threads had run")
    assert proc.returncode == 0, stderr
    assert _files(Path(stdout.strip().splitlines()[-1])) == one

    monkeypatch.setattr(pools, "forks", lambda: False)  # loky's pool, as on macOS
    assert _files(ingest(settings("spawned", 2), progress=False)) == one


_BUILD_SHARD = cache_module._build_shard


def _killed_in_a_worker(ingesting_pid: int, job, boxes, s):
    # the ingesting process builds its own shards as usual; a worker dies
    if os.getpid() != ingesting_pid:
        os.kill(os.getpid(), signal.SIGKILL)  # what the out-of-memory killer does
    return _BUILD_SHARD(job, boxes, s)


@pytest.mark.parametrize("forked", [True, False], ids=["forked", "loky"])
def test_a_worker_killed_mid_ingestion_is_named_and_leaves_no_cache(
    tiny_dataset: Path, tmp_path: Path, monkeypatch, forked: bool
):
    ds, _ = _subset(tiny_dataset, tmp_path / "ds")
    if not forked:
        monkeypatch.setattr(pools, "forks", lambda: False)
    monkeypatch.setattr(cache_module, "_build_shard", partial(_killed_in_a_worker, os.getpid()))
    cfg = data_config(ds, tmp_path / "cache", ["data.ingest_workers=2"])
    died = r"a worker process died while ingesting \S+/recordings/rec_\d+ or another"
    with pytest.raises(IngestError, match=died + r"(.|\n)*data.ingest_workers=1"):
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    assert not list((tmp_path / "cache").glob("*/meta.json"))  # never a partial cache


def test_a_failed_ingestion_leaves_no_cache(tiny_dataset: Path, tmp_path: Path):
    ds = _copy_dataset(tiny_dataset, tmp_path / "ds")
    victim = _manifest(ds)[3]["recording"]
    (ds / "recordings" / victim).unlink()
    shutil.copytree(tiny_dataset / "recordings" / victim, ds / "recordings" / victim)
    mcap = ds / "recordings" / victim / f"{victim}_0.mcap"
    mcap.write_bytes(mcap.read_bytes()[:20000])
    cfg = data_config(ds, tmp_path / "cache", ["data.ingest_workers=1"])
    with pytest.raises(IngestError, match=rf"{victim}_0\.mcap.*(corrupt|truncated)"):
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    leftovers = [p.name for p in (tmp_path / "cache").iterdir() if p.name != "shards"]
    assert leftovers == []
    assert not list((tmp_path / "cache" / "shards").glob(f"{victim}-*"))


def test_manifest_problems_are_errors(tiny_dataset: Path, tmp_path: Path):
    ds = _copy_dataset(tiny_dataset, tmp_path / "ds")
    rows = _manifest(ds)
    with open(ds / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows[1:])
    cfg = data_config(ds, tmp_path / "cache")
    with pytest.raises(IngestError, match=rf"no row for recording\(s\) \['{rows[0]['recording']}'"):
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    rows[1]["label"] = "bottle_quarter"
    with open(ds / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(IngestError, match=r"manifest.csv:3: recording .* 'bottle_quarter'"):
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)


def test_bad_data_configs_name_the_key(tiny_dataset: Path, tmp_path: Path):
    cfg = data_config(tiny_dataset, tmp_path)
    with pytest.raises(DataConfigError, match=r"data.modalities has 'smell' but data.streams"):
        ingest_settings(parse_data_config(cfg | {"modalities": ["smell"]}))
    with pytest.raises(DataConfigError, match=r"data.held.method must be one of"):
        ingest_settings(parse_data_config(cfg | {"held": cfg["held"] | {"method": "magic"}}))
    with pytest.raises(DataConfigError, match=r"data.sync.lead='vision' is not a selected"):
        ingest_settings(parse_data_config(cfg | {"modalities": ["tactile", "proprio"]}))
    bad_src = cfg["streams"] | {
        "tactile": {
            "type": "vector",
            "sources": [{"topic": "/t", "fields": ["fx"], "array": "data"}],
        }
    }
    with pytest.raises(DataConfigError, match=r"sources\[0\]: array, key and keys go together"):
        ingest_settings(parse_data_config(cfg | {"streams": bad_src}))


# --------------------------------------------------------------------------- recordings


def _one(tiny_dataset: Path, tmp_path: Path, cfg_changes: dict, rec_index: int = 0):
    row = _manifest(tiny_dataset)[rec_index]
    cfg = data_config(tiny_dataset, tmp_path)
    for k, v in cfg_changes.items():
        cfg[k] = v
    s = ingest_settings(parse_data_config(cfg))
    boxes = {m: Boxes.load(tiny_dataset / c.box.settings.file) for m, c in s.images.items()}
    return ingest_recording(
        tiny_dataset / "recordings" / row["recording"], row["recording"], row, boxes, s
    )


def test_missing_joint_or_sensor_is_counted_then_an_error(tiny_dataset: Path, tmp_path: Path):
    cfg = data_config(tiny_dataset, tmp_path)
    streams = json.loads(json.dumps(cfg["streams"]))
    streams["tactile"]["sources"][0]["keys"] = [0, 1, 2, 3, 9]
    with pytest.raises(
        IngestError,
        match=r"no message on /right/AllSensors has id\(s\) \[9\] \(they have id \[0, 1, 2, 3, "
        r"4\]\)\. Fix data.streams.tactile.sources\[0\].keys",
    ):
        _one(tiny_dataset, tmp_path, {"streams": streams})
    streams = json.loads(json.dumps(cfg["streams"]))
    streams["proprio"]["sources"][0]["fields"] = ["position", "torque"]
    with pytest.raises(IngestError, match=r"no field 'torque'"):
        _one(tiny_dataset, tmp_path, {"streams": streams})
    # the simulated hand drops a sensor now and then: those messages are counted
    _, stats = _one(tiny_dataset, tmp_path, {}, rec_index=2)
    assert stats["kept"] > 0 and set(stats["dropped"]) <= {
        "not held",
        "missing entries (/right/AllSensors)",
        "no box",
    }


def test_without_vision_the_lowest_rate_sense_leads(tiny_dataset: Path, tmp_path: Path):
    cfg = data_config(tiny_dataset, tmp_path)
    arrays, stats = _one(
        tiny_dataset,
        tmp_path,
        {"modalities": ["tactile", "proprio"], "sync": cfg["sync"] | {"lead": None}},
    )
    assert "vision" not in arrays
    # joints (40 Hz) lead tactile (50 Hz): each joint sample once, its stamps are the lead
    assert np.array_equal(arrays["lead_ns"], arrays["stamp_proprio"])
    assert len(np.unique(arrays["stamp_tactile"])) == len(arrays["stamp_tactile"])
    held_s = (arrays["lead_ns"][-1] - arrays["lead_ns"][0]) / 1e9
    assert abs(stats["kept"] / held_s - 40) < 4


def test_manifest_held_window_and_no_held_filter(tiny_dataset: Path, tmp_path: Path):
    cfg = data_config(tiny_dataset, tmp_path)
    row = _manifest(tiny_dataset)[0]
    arrays, _ = _one(tiny_dataset, tmp_path, {"held": cfg["held"] | {"method": "manifest"}})
    assert arrays["lead_ns"].min() >= int(row["held_start_ns"])
    assert arrays["lead_ns"].max() <= int(row["held_end_ns"])
    everything, stats = _one(tiny_dataset, tmp_path, {"held": cfg["held"] | {"method": "none"}})
    assert len(everything["lead_ns"]) > len(arrays["lead_ns"])
    assert "not held" not in stats["dropped"] and stats["dropped"]["no box"] > 0


def test_thresholds_that_never_fire_say_what_to_change(tiny_dataset: Path, tmp_path: Path):
    cfg = data_config(tiny_dataset, tmp_path)
    with pytest.raises(IngestError, match=r"never exceeds data.held.on_threshold=1e\+09"):
        _one(
            tiny_dataset,
            tmp_path,
            {"held": cfg["held"] | {"on_threshold": 1e9, "off_threshold": 1e8}},
        )


def test_non_cdr_bag_is_refused(tmp_path: Path):
    cfg = data_config(tmp_path, tmp_path)
    s = ingest_settings(
        parse_data_config(
            cfg
            | {
                "modalities": ["tactile"],
                "held": cfg["held"] | {"method": "none"},
                "sync": cfg["sync"] | {"lead": None},
                "streams": {
                    "tactile": {
                        "type": "vector",
                        "sources": [{"topic": "/test_topic", "fields": ["int32_value"]}],
                    }
                },
            }
        )
    )
    with pytest.raises(BagReadError, match="/test_topic is serialized as 'wrong_format'"):
        ingest_recording(FIXTURES / "rosbag2" / "wrong_rmw_test", "w", {}, {}, s)


# ------------------------------------------------------------ synthetic bags for edge cases


def _header(ns: int) -> dict:
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""}


def _wrench_bag(
    path: Path, n: int = 100, nan_at: int | None = None, swap_at: int | None = None
) -> None:
    """Two fingers as WrenchStamped topics (100 Hz) and a joint (20 Hz)."""
    t0 = 10**18
    with BagWriter(path) as w:
        for f in ("/thumb", "/index"):
            w.add_topic(f"{f}/wrench", "geometry_msgs/msg/WrenchStamped")
        w.add_topic("/joints", "sensor_msgs/msg/JointState")
        stamps = [t0 + i * 10**7 for i in range(n)]
        if swap_at is not None:
            stamps[swap_at], stamps[swap_at + 1] = stamps[swap_at + 1], stamps[swap_at]
        for i, ts in enumerate(stamps):
            for k, f in enumerate(("/thumb", "/index")):
                fx = float("nan") if i == nan_at and k == 0 else float(i)
                msg = {
                    "header": _header(ts),
                    "wrench": {
                        "force": {"x": fx, "y": float(k), "z": 1.0},
                        "torque": {"x": 0.0, "y": 0.0, "z": 0.0},
                    },
                }
                w.write(f"{f}/wrench", msg, t0 + i * 10**7 + 1000 + k)
            if i % 5 == 0:
                w.write(
                    "/joints",
                    {
                        "header": _header(ts),
                        "name": ["b", "a"],
                        "position": [2.0, float(i)],
                        "velocity": [0.0, 0.0],
                        "effort": [0.0, 0.0],
                    },
                    t0 + i * 10**7 + 2000,
                )


def _wrench_settings(tmp_path: Path):
    cfg = data_config(tmp_path, tmp_path)
    return ingest_settings(
        parse_data_config(
            cfg
            | {
                "modalities": ["tactile", "proprio"],
                "held": cfg["held"] | {"method": "none"},
                "sync": cfg["sync"] | {"lead": None, "slop_ms": 3.0},
                "streams": {
                    "tactile": {
                        "type": "vector",
                        "sources": [
                            {"topic": f"{f}/wrench", "fields": ["wrench.force.x", "wrench.force.y"]}
                            for f in ("/thumb", "/index")
                        ],
                    },
                    "proprio": {
                        "type": "vector",
                        "sources": [{"topic": "/joints", "names": ["a"], "fields": ["position"]}],
                    },
                },
            }
        )
    )


def test_several_topics_concatenate_into_one_modality(tmp_path: Path):
    _wrench_bag(tmp_path / "bag")
    arrays, stats = ingest_recording(tmp_path / "bag", "bag", {}, None, _wrench_settings(tmp_path))
    assert arrays["tactile"].shape == (20, 4)  # (thumb x, y, index x, y) per joint sample
    assert np.allclose(arrays["tactile"][:, 0], arrays["proprio"][:, 0])  # same instant
    assert np.allclose(arrays["tactile"][:, 1], 0) and np.allclose(arrays["tactile"][:, 3], 1)
    assert stats["kept"] == 20


def test_nan_values_are_dropped_and_counted_and_stamps_sorted(tmp_path: Path):
    _wrench_bag(tmp_path / "bag", nan_at=10, swap_at=40)
    arrays, stats = ingest_recording(tmp_path / "bag", "bag", {}, None, _wrench_settings(tmp_path))
    assert stats["dropped"]["non-finite values (/thumb/wrench)"] == 1
    assert any("not monotonic" in w for w in stats["warnings"])
    assert np.all(np.diff(arrays["stamp_tactile"]) > 0)
    # the joint sample at message 10 lost its thumb partner within the 3 ms slop
    assert stats["kept"] == 19


def test_ingest_command_line_builds_then_reuses(tiny_dataset: Path, tmp_path: Path):
    from conftest import run_cli

    args = [
        f"data.dataset_dir={tiny_dataset}",
        f"data.cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={tmp_path / 'logs'}",
    ]
    first = run_cli("fillsense.ingest", *args)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "samples from 14 recordings" in first.stdout and "dropped: not held" in first.stdout
    # a quiet console: the per-recording lines are in the log, with hydra.verbose=true on it too
    assert "kept" not in first.stderr + first.stdout
    assert "kept" in (tmp_path / "logs" / "ingest.log").read_text()
    again = run_cli("fillsense.ingest", *args, "hydra.verbose=true")
    assert again.returncode == 0 and "is up to date" in again.stderr + again.stdout
    bad = run_cli("fillsense.ingest", *args, "data.dataset_dir=/nonexistent")
    assert bad.returncode == 2 and "/nonexistent does not exist" in bad.stderr


def _error_lines(message: str) -> list[str]:
    return [line for line in message.splitlines() if line.startswith("  ")]


def test_a_wrong_topic_is_one_line_for_all_the_bags_and_names_the_key(
    tiny_dataset: Path, tmp_path: Path
):
    """A data config that does not fit the bags: one line for the problem, however many
    bags it hits, with the config key to fix and the topics the bags have; nothing says to
    re-copy bags that are fine."""
    from conftest import run_cli

    proc = run_cli(
        "fillsense.ingest",
        f"data.dataset_dir={tiny_dataset}",
        f"data.cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={tmp_path / 'logs'}",
        "data.ingest_workers=2",  # the errors come back from a worker process
        "data.streams.tactile.sources.0.topic=/right/AllSensor",
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    (line,) = _error_lines(proc.stderr)
    assert line.startswith("  14 of 14 recordings (rec_0000, rec_0001, rec_0002, ...): ")
    assert "missing topic /right/AllSensor (data.streams.tactile.sources[0].topic)" in line
    # every topic the bags have, the nearest first
    assert "nearest first: /right/AllSensors, " in line
    assert "/head_camera/color/image_raw/compressed" in line
    assert "Fix data.streams.tactile.sources[0].topic in the data config" in line
    assert "fix the data config" in proc.stderr and "re-copy" not in proc.stderr


def test_a_wrong_joint_name_is_one_line_beside_a_bag_that_cannot_be_read(
    tiny_dataset: Path, tmp_path: Path
):
    ds, recs = _subset(tiny_dataset, tmp_path / "ds")
    _damage(ds, tiny_dataset, recs[0], 3000)  # cut inside its first chunk: re-copy it
    cfg = data_config(ds, tmp_path / "cache", ["data.ingest_workers=2"])
    names = cfg["streams"]["proprio"]["sources"][0]["names"]
    cfg["streams"]["proprio"]["sources"][0]["names"] = [
        "r_jiont2" if n == "r_joint2" else n for n in names
    ]
    with pytest.raises(IngestError) as err:
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    message = str(err.value)
    damaged, wrong = _error_lines(message)
    assert damaged.startswith(f"  {recs[0]}: ") and "first complete chunk" in damaged
    assert wrong == (
        f"  3 of 4 recordings ({', '.join(recs[1:])}): no message on "
        "/right/open_manipulator_p/joint_states has name(s) ['r_jiont2'] ('r_jiont2': nearest "
        "['r_joint2', 'r_joint8', 'r_joint7']). Fix data.streams.proprio.sources[0].names in "
        "the data config"
    )
    assert message.splitlines()[-1] == (
        "fix the data config as said above; re-copy or remove the other bags (no recording "
        "could be ingested)"
    )
    # the causal rules, message by message, name it the same way
    with pytest.raises(IngestError) as err:
        ingest(ingest_settings(parse_data_config(cfg | {"causal": True})), progress=False)
    assert _error_lines(str(err.value)) == [damaged, wrong]


def _damage(ds: Path, source: Path, recording: str, keep: float | int) -> Path:
    """Replace ``recording``'s symlinked bag by a copy whose .mcap is cut after ``keep``
    bytes (a share of the file when a float): a robot that lost power while recording."""
    (ds / "recordings" / recording).unlink()
    shutil.copytree(source / "recordings" / recording, ds / "recordings" / recording)
    mcap = ds / "recordings" / recording / f"{recording}_0.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * keep) if isinstance(keep, float) else keep])
    return mcap


def _subset(tiny_dataset: Path, dst: Path, n: int = 4) -> tuple[Path, list[str]]:
    recs = [r["recording"] for r in _manifest(tiny_dataset)][:n]
    return _copy_dataset(tiny_dataset, dst, recs), recs


def test_a_truncated_bag_gives_its_valid_prefix(tiny_dataset: Path, tmp_path: Path, caplog):
    ds, recs = _subset(tiny_dataset, tmp_path / "ds")
    full = ingest(
        ingest_settings(
            parse_data_config(data_config(ds, tmp_path / "c0", ["data.ingest_workers=1"]))
        ),
        progress=False,
    )
    victim = recs[1]
    _damage(ds, tiny_dataset, victim, 0.6)  # no summary, no footer, a cut chunk
    cfg = data_config(ds, tmp_path / "cache", ["data.ingest_workers=1"])
    with caplog.at_level("WARNING"):
        cache = ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    assert any(
        "truncated MCAP" in r.getMessage() and victim in r.getMessage() for r in caplog.records
    )
    meta, before = (
        json.loads((cache / "meta.json").read_text()),
        json.loads((full / "meta.json").read_text()),
    )
    stats = meta["recordings"][victim]
    ((file, lost),) = stats["truncated"].items()
    assert file.endswith(f"{victim}_0.mcap") and lost["lost_bytes"] > 0 and lost["valid_bytes"] > 0
    # metadata.yaml counts the messages: what the cut cost, per topic
    # of the topics it reads: the sensors, not the robot's frames and lens
    robot = {"/tf", "/tf_static", "/head_camera/color/camera_info"}
    assert set(lost["lost_messages"]) == set(Bag(ds / "recordings" / victim).topics) - robot
    assert all(n > 0 for n in lost["lost_messages"].values())
    assert 0 < stats["kept"] < before["recordings"][victim]["kept"]
    assert meta["skipped"] == {} and set(meta["recordings"]) == set(recs)
    # the prefix's samples are the first ones of the whole recording, unchanged
    with open(cache / "index.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["recording"] == victim]
    with open(full / "index.csv") as f:
        whole = [r for r in csv.DictReader(f) if r["recording"] == victim]
    assert [r["stamp_ns"] for r in rows] == [r["stamp_ns"] for r in whole[: len(rows)]]
    a, b = np.load(cache / "tactile.npy"), np.load(full / "tactile.npy")
    assert np.array_equal(
        a[[int(r["index"]) for r in rows]], b[[int(r["index"]) for r in whole[: len(rows)]]]
    )


def test_bad_recordings_fail_together_or_are_skipped(tiny_dataset: Path, tmp_path: Path, caplog):
    ds, recs = _subset(tiny_dataset, tmp_path / "ds")
    bad = recs[0], recs[2]
    for r in bad:
        _damage(ds, tiny_dataset, r, 3000)  # cut inside its first chunk: nothing to recover
    cfg = data_config(ds, tmp_path / "cache", ["data.ingest_workers=2"])
    with pytest.raises(IngestError) as err:
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    message = str(err.value)
    assert "2 of 4 recordings" in message and "on_bad_recording=skip" in message
    for r in bad:
        assert f"{r}_0.mcap" in message and "first complete chunk" in message
    assert not list((tmp_path / "cache").glob("*/meta.json"))  # never a partial cache

    skip = data_config(
        ds, tmp_path / "cache", ["data.ingest_workers=2", "data.on_bad_recording=skip"]
    )
    with caplog.at_level("WARNING"):
        cache = ingest(ingest_settings(parse_data_config(skip)), progress=False)
    assert any("left out 2 bad recording" in r.getMessage() for r in caplog.records)
    meta = json.loads((cache / "meta.json").read_text())
    assert sorted(meta["skipped"]) == sorted(bad) and set(meta["recordings"]) == {recs[1], recs[3]}
    with open(cache / "index.csv") as f:
        assert {r["recording"] for r in csv.DictReader(f)} == {recs[1], recs[3]}
    assert (
        ingest(ingest_settings(parse_data_config(skip)), progress=False) == cache
    )  # the same cache again
    with pytest.raises(DataConfigError, match="on_bad_recording"):
        ingest_settings(
            parse_data_config(data_config(ds, tmp_path / "cache", ["data.on_bad_recording=ignore"]))
        )


def _rewrite_with_rosbags(src: Path, dst: Path, recordings: list[str], storage: str) -> Path:
    """``recordings`` of the dataset ``src`` written again by an independent writer, rosbags'
    (message definitions from its typestore), in ``storage``: the same messages, bytes and
    log times."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    _copy_dataset(src, dst, recordings)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    for rec in recordings:
        (dst / "recordings" / rec).unlink()
        store = get_typestore(Stores.ROS2_HUMBLE)
        with (
            open(src / "recordings" / rec / f"{rec}_0.mcap", "rb") as f,
            Writer(dst / "recordings" / rec, version=8, storage_plugin=plugin) as w,
        ):
            conns = {}
            for schema, ch, msg in make_reader(f).iter_messages(log_time_order=False):
                if ch.id not in conns:
                    store.register(get_types_from_msg(schema.data.decode(), schema.name))
                    conns[ch.id] = w.add_connection(ch.topic, schema.name, typestore=store)
                w.write(conns[ch.id], msg.log_time, msg.data)
    return dst


def test_sqlite3_bags_give_the_same_cache_as_mcap_bags(tiny_dataset: Path, tmp_path: Path):
    """ROS 2 Humble records sqlite3 (.db3) by default: read through rosbags, the same
    messages give the same samples as MCAP bags, whichever wrote them."""
    recs = [r["recording"] for r in _manifest(tiny_dataset)][:3]
    caches = {}
    for storage in ("sqlite3", "mcap"):
        ds = _rewrite_with_rosbags(tiny_dataset, tmp_path / storage, recs, storage)
        suffix = ".db3" if storage == "sqlite3" else ".mcap"
        assert [p.suffix for p in (ds / "recordings" / recs[0]).glob(f"*{suffix}")] == [suffix]
        cfg = data_config(ds, tmp_path / f"cache_{storage}", ["data.ingest_workers=1"])
        caches[storage] = ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    ds = _copy_dataset(tiny_dataset, tmp_path / "simulated", recs)
    cfg = data_config(ds, tmp_path / "cache_simulated", ["data.ingest_workers=1"])
    caches["simulated"] = ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    ref = caches["simulated"]
    with open(ref / "index.csv") as f:
        index = f.read()
    for storage in ("sqlite3", "mcap"):
        with open(caches[storage] / "index.csv") as f:
            assert f.read() == index, storage
        for m in ("vision", "tactile", "proprio"):
            assert np.array_equal(np.load(caches[storage] / f"{m}.npy"), np.load(ref / f"{m}.npy"))
    bag = Bag(tmp_path / "sqlite3" / "recordings" / recs[0])
    assert bag.storage == "sqlite3"
    # annotating: the same frames from either storage
    from fillsense.apps.export_frames import export_frames
    from fillsense.apps.inspect import inspect_bag

    topic = "/head_camera/color/image_raw/compressed"
    coco = {
        name: export_frames(
            [path], tmp_path / f"frames_{name}", topic=topic, every_nth=10, log=lambda s: None
        )
        for name, path in (
            ("sqlite3", bag.path),
            ("simulated", tiny_dataset / "recordings" / recs[0]),
        )
    }
    assert [i["stamp_ns"] for i in coco["sqlite3"]["images"]] == [
        i["stamp_ns"] for i in coco["simulated"]["images"]
    ]
    assert inspect_bag(bag.path)["ok"]
    with pytest.raises(BagReadError, match=r"\.db3: a sqlite3 bag is read as its folder"):
        Bag(bag.files[0])


def test_sources_pick_entries_by_name_and_by_key_in_any_order():
    """A source reads the selected names or keys wherever a message puts them, message by
    message (the names' positions are remembered per names list, never assumed)."""
    from types import SimpleNamespace as NS

    from fillsense.ingest.fields import FieldError, MissingEntries, Source

    joints = Source.from_config(
        {"topic": "/j", "names": ["b", "a"], "fields": ["position", "effort"]}, "s"
    )
    first = NS(name=["a", "b", "c"], position=[1.0, 2.0, 3.0], effort=[4.0, 5.0, 6.0])
    turned = NS(name=["c", "b", "a"], position=[3.0, 2.0, 1.0], effort=[6.0, 5.0, 4.0])
    for msg in (first, turned, first):
        assert joints.extract(msg).tolist() == [2.0, 1.0, 5.0, 4.0]
    with pytest.raises(MissingEntries):
        joints.extract(NS(name=["a", "c"], position=[1.0, 3.0], effort=[4.0, 6.0]))
    with pytest.raises(MissingEntries):  # JointState may leave effort empty
        joints.extract(NS(name=["a", "b"], position=[1.0, 2.0], effort=[]))
    torque = Source.from_config({"topic": "/j", "names": ["a"], "fields": ["torque"]}, "s")
    with pytest.raises(FieldError, match=r"topic /j: no field 'torque'"):
        torque.extract(first)

    fingers = Source.from_config(
        {"topic": "/t", "array": "data", "key": "id", "keys": [2, 0], "fields": ["fx", "fz"]}, "s"
    )
    entries = [NS(id=i, fx=10 * i, fz=10 * i + 1) for i in range(3)]
    assert fingers.extract(NS(data=entries)).tolist() == [20.0, 21.0, 0.0, 1.0]
    assert fingers.extract(NS(data=entries[::-1])).tolist() == [20.0, 21.0, 0.0, 1.0]
    with pytest.raises(MissingEntries):
        fingers.extract(NS(data=entries[:2]))
    bad = Source.from_config(
        {"topic": "/t", "array": "data", "key": "id", "keys": [0], "fields": ["fq"]}, "s"
    )
    with pytest.raises(FieldError, match=r"topic /t: no field 'fq'"):
        bad.extract(NS(data=entries))
    plain = Source.from_config({"topic": "/w", "fields": ["wrench.force.x", "data"]}, "s")
    msg = NS(wrench=NS(force=NS(x=1.5)), data=[2.0, 3.0])
    assert plain.extract(msg).tolist() == [1.5, 2.0, 3.0]

"""Nothing is lost or half-written when things go wrong."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import NO_REFERENCES, REPO
from fillsense.bags.reader import Bag, BagReadError


@pytest.mark.slow
def test_killed_ingestion_leaves_no_cache_and_the_rerun_matches(
    tiny_dataset: Path, tiny_cache_cfg: dict, tmp_path: Path
):
    cache = tmp_path / "cache"
    cmd = [
        sys.executable,
        "-m",
        "fillsense.ingest",
        f"data.dataset_dir={tiny_dataset}",
        f"data.cache_dir={cache}",
        "data.ingest_workers=1",
        f"hydra.run.dir={tmp_path}/l",
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 60
    while time.time() < deadline and len(list((cache / "shards").glob("*.npz"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(list((cache / "shards").glob("*.npz"))) < 14, "finished before the kill"
    assert not list(cache.glob("*/meta.json")), "a killed run left a complete-looking cache"
    assert subprocess.run(cmd, cwd=REPO, capture_output=True).returncode == 0
    (rebuilt,) = [p.parent for p in cache.glob("*/meta.json")]
    (reference,) = [
        p.parent
        for p in Path(tiny_cache_cfg["cache_dir"]).glob("*/meta.json")
        if p.parent.name == rebuilt.name
    ]
    for name in ("vision.npy", "tactile.npy", "proprio.npy", "index.csv"):
        a, b = rebuilt / name, reference / name
        if name.endswith(".npy"):
            assert np.array_equal(np.load(a), np.load(b)), name
        else:
            assert a.read_text() == b.read_text()


def test_fuzzed_bags_raise_clear_errors(tiny_dataset: Path, tmp_path: Path):
    """Truncated and bit-flipped copies of a simulated bag: the reader, by messages and by
    rows, raises BagReadError (naming the file), reads the valid prefix of a cut file and says
    so (``Bag.truncated``), or reads what is intact; nothing else escapes and nothing hangs."""
    rec = sorted((tiny_dataset / "recordings").iterdir())[0]
    data = (rec / f"{rec.name}_0.mcap").read_bytes()
    rng = np.random.default_rng(0)
    topics = [
        "/right/AllSensors",
        "/right/open_manipulator_p/joint_states",
        "/head_camera/color/image_raw/compressed",
    ]
    outcomes: dict[tuple[str, str], int] = {}
    for i in range(40):
        broken = bytearray(data)
        kind = "cut" if i % 2 == 0 else "flip"
        if kind == "cut":
            broken = broken[: int(rng.integers(1, len(data)))]
        else:
            for pos in rng.integers(0, len(data), 8):
                broken[pos] ^= 1 << int(rng.integers(0, 8))
        path = tmp_path / f"fuzz_{i}.mcap"
        path.write_bytes(bytes(broken))
        started = time.perf_counter()
        try:
            bag = Bag(path)
            for topic in topics:
                if topic in bag.topics:
                    for _ in bag.messages([topic], time_base="log"):
                        pass
                    # and chunk by chunk, as ingestion reads (bags/chunks.py)
                    bag.rows([topic], time_base="log", keep={topics[-1]: lambda p: p % 10 == 0})
            result = "prefix" if bag.truncated else "read"
        except BagReadError as e:
            assert path.name in str(e)
            result = "error"
        outcomes[kind, result] = outcomes.get((kind, result), 0) + 1
        assert time.perf_counter() - started < 10
    # a cut file is never read as if it were whole
    assert outcomes.get(("cut", "read"), 0) == 0, outcomes
    assert outcomes.get(("cut", "prefix"), 0) >= 5, outcomes
    # a flipped bit mostly lands in a JPEG payload, which the reader passes on undecoded


@pytest.mark.slow
def test_killed_training_resumes_to_the_same_metrics(tiny_cache_cfg: dict, tmp_path: Path, caplog):
    # The kill is planted (tests/faults.py: SIGKILL of its own process at the start of epoch
    # 5 while the armed file exists), not timed from outside: on a fast CPU a run of tiny
    # epochs outran a kill sent 0.3 s after its first checkpoint. Every run has the same
    # callback, so the same config; only the armed file differs. The killed run is a process
    # of its own (the kill ends it); the uninterrupted run and the resumed one run here, all
    # three on one thread, so that all three compute the same.
    import json
    import logging

    import torch

    from fillsense.apps.train import run
    from fillsense.utils.compose import compose_config

    armed = tmp_path / "kill.armed"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]),
    }
    overrides = [
        "strategy=sensor_fusion",
        "modalities=[tactile,proprio]",
        "strategy.epochs=12",
        "threads=1",
        NO_REFERENCES,
        f"data.dataset_dir={tiny_cache_cfg['dataset_dir']}",
        f"data.cache_dir={tiny_cache_cfg['cache_dir']}",
        f"store_dir={tmp_path / 'store'}",
        f"+callbacks.kill={{_target_:faults.Fault,action:kill,armed:'{armed}',"
        "run:'${strategy.name}',target:sensor_fusion,epoch:5}",
    ]
    run(compose_config("train", overrides), tmp_path / "whole")
    killed = tmp_path / "killed"
    armed.touch()
    proc = subprocess.run(
        [sys.executable, "-m", "fillsense.train", *overrides, f"hydra.run.dir={killed}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=env,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    armed.unlink()
    last = killed / "checkpoints" / "last.ckpt"
    assert not (killed / "metrics.json").exists(), "finished before the kill"
    epoch_at_kill = torch.load(last, weights_only=True)["epoch"]
    assert epoch_at_kill < 11
    with caplog.at_level(logging.INFO, logger="fillsense"):
        run(compose_config("train", overrides), killed)
    assert "resuming from" in caplog.text
    a = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    b = json.loads((killed / "metrics.json").read_text())
    # exact: the same computation run twice (the same kernels on the same shapes, on this
    # machine and one thread), the resumed run restoring weights, optimizer state and the
    # epoch's shuffle
    for key in ("accuracy", "per_class_accuracy", "confusion_matrix", "n_val"):
        assert a[key] == b[key], key

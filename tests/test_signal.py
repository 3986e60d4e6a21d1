"""The default simulated data must carry signal that transfers to lifts never seen in
training: a plain logistic regression on the cached features, with whole lifts held out, beats
chance by a clear margin. If the simulator's physics stops carrying weight, shape or
compliance through the sensors consistently across lifts, this fails."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from conftest import data_config, run_cli
from knownanswer import logistic_regression

PER_CLASS = 5  # lifts per class: 5 folds, each holding out one lift of every class


@pytest.fixture(scope="module")
def touch_and_joints(tmp_path_factory) -> dict:
    """A small default-physics dataset, ingested without vision (joints lead the sync)."""
    from fillsense.ingest import ingest, ingest_settings, parse_data_config

    root = tmp_path_factory.mktemp("signal")
    proc = run_cli(
        "fillsense.simulate",
        "scale=tiny",
        f"scale.episodes_per_class={PER_CLASS}",
        "scale.image_width=96",
        "scale.image_height=64",
        "scale.move_s=[1.0,1.5]",  # shorter moves: the lifts differ as much, in fewer frames
        "timing.camera_hz=3",  # the test reads no image: the camera at a tenth of its rate
        f"out_dir={root / 'ds'}",
        "workers=2",
        f"hydra.run.dir={root / 'logs'}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = data_config(
        root / "ds", root / "cache", ["data.modalities=[tactile,proprio]", "data.sync.lead=null"]
    )
    cache = ingest(ingest_settings(parse_data_config(cfg)), progress=False)
    with open(cache / "index.csv") as f:
        rows = list(csv.DictReader(f))
    names = cfg["class_names"]
    return {
        "tactile": np.load(cache / "tactile.npy"),
        "proprio": np.load(cache / "proprio.npy"),
        "label": np.array([names.index(r["label"]) for r in rows]),
        "recording": np.array([r["recording"] for r in rows]),
        "classes": len(names),
    }


def lifts_held_out_accuracy(x: np.ndarray, y: np.ndarray, rec: np.ndarray, classes: int):
    """Mean accuracy over folds that each hold out one whole lift of every class."""
    rng = np.random.default_rng(0)
    fold_of = {}
    for c in range(classes):
        lifts = sorted(set(rec[y == c]))
        for i, r in enumerate(rng.permutation(lifts)):
            fold_of[r] = i % PER_CLASS
    fold = np.array([fold_of[r] for r in rec])
    accs = []
    for k in range(PER_CLASS):
        tr, va = fold != k, fold == k
        mean, std = x[tr].mean(0), x[tr].std(0) + 1e-6
        xt = torch.tensor((x[tr] - mean) / std, dtype=torch.float32)
        model = logistic_regression(xt, torch.tensor(y[tr]), classes, l2=1e-3, max_iter=300)
        with torch.no_grad():
            pred = model(torch.tensor((x[va] - mean) / std, dtype=torch.float32)).argmax(1)
        accs.append(float((pred.numpy() == y[va]).mean()))
    return float(np.mean(accs))


@pytest.mark.slow
def test_touch_and_joints_carry_signal_across_lifts(touch_and_joints: dict):
    d = touch_and_joints
    chance = 1 / d["classes"]
    acc = {
        m: lifts_held_out_accuracy(d[m], d["label"], d["recording"], d["classes"])
        for m in ("tactile", "proprio")
    }
    both = np.concatenate([d["tactile"], d["proprio"]], 1)
    acc["both"] = lifts_held_out_accuracy(both, d["label"], d["recording"], d["classes"])
    print(acc)
    # Chance is 14 %; before the physics carried shape and consistent loads, this learner got
    # about 20 % from touch and 30 % from the joints on lifts it had not seen.
    assert acc["tactile"] > 2.5 * chance, acc
    assert acc["proprio"] > 2.0 * chance, acc
    assert acc["both"] > 3.0 * chance, acc
    assert acc["both"] > max(acc["tactile"], acc["proprio"]), acc

"""Robustness to noisy or missing senses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from conftest import run_main, train_config
from fillsense.apps.robustness import corrupt, evaluate_run
from fillsense.apps.robustness import main as robustness_main
from fillsense.apps.train import run
from fillsense.rundir.load import load_run


@pytest.fixture(scope="module")
def fusion_runs(tiny_cache_cfg, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("robust")
    out = {}
    for s in ("soft_vote", "mid_fusion", "sensor_fusion"):
        run(train_config(tiny_cache_cfg, d / "store", s, ["modalities=[tactile,proprio]"]), d / s)
        out[s] = d / s
    return out


@pytest.mark.slow
def test_level_zero_is_the_runs_accuracy_and_unused_senses_change_nothing(fusion_runs):
    for strategy, path in fusion_runs.items():
        trained = load_run(path)
        rows = evaluate_run(trained, ["tactile", "vision"])
        accuracy = json.loads((path / "metrics.json").read_text())["accuracy"]
        zero = [r for r in rows if r["level"] == 0.0 and r["corruption"] != "missing"]
        assert zero and all(r["accuracy"] == pytest.approx(accuracy, abs=1e-6) for r in zero)
        unused = [r for r in rows if r["corrupted"] == "vision"]
        assert {r["corruption"] for r in unused} >= {"gaussian", "blur", "missing"}
        assert all(r["accuracy"] == pytest.approx(accuracy, abs=1e-6) for r in unused), strategy
        # a strong corruption of a sense in use reaches the model: its scores change
        batch = {
            "tactile": torch.randn(8, 15),
            "proprio": torch.randn(8, 69),
            "label": torch.zeros(8, dtype=torch.long),
        }
        noisy = corrupt(
            batch, "tactile", "gaussian", 2.0, trained.norm, torch.Generator().manual_seed(0)
        )
        with torch.no_grad():
            clean_p = trained.module.evaluate(batch).scores
            noisy_p = trained.module.evaluate(noisy).scores
        assert not torch.allclose(clean_p, noisy_p), strategy


@pytest.mark.slow
def test_missing_sense_per_strategy(fusion_runs):
    """Votes vote without it, mid fusion reads a uniform distribution, sensor fusion the
    training mean: each still answers for every sample."""
    for path in fusion_runs.values():
        trained = load_run(path)
        batch = {
            "tactile": torch.randn(4, 15),
            "proprio": torch.randn(4, 69),
            "label": torch.zeros(4, dtype=torch.long),
        }
        gone = corrupt(batch, "proprio", "missing", 1.0, trained.norm, torch.Generator())
        assert "proprio" not in gone
        out = trained.module.evaluate(gone)
        assert out.pred.shape == (4,) and torch.isfinite(out.scores).all()


@pytest.mark.slow
def test_command_line_writes_table_and_curves(fusion_runs, tmp_path, capsys):
    proc = run_main(
        "fillsense.robustness",
        str(fusion_runs["soft_vote"]),
        str(fusion_runs["mid_fusion"]),
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "robustness.png").stat().st_size > 5000
    text = (tmp_path / "robustness.csv").read_text()
    assert "soft_vote" in text and "mid_fusion" in text and "missing" in text
    # its error, from the app's own main (a second process would import Lightning for it)
    assert robustness_main([str(tmp_path / "none")]) == 2
    assert "no trained run" in capsys.readouterr().err


@pytest.mark.slow
def test_runs_over_other_senses_are_other_curves(fusion_runs, tiny_cache_cfg, tmp_path):
    """Soft vote over two senses and over three are two models: never averaged into one
    curve or line (#16)."""
    three = tmp_path / "soft_vote3"
    store = fusion_runs["soft_vote"].parent / "store"  # the tactile and proprio nets reused
    run(train_config(tiny_cache_cfg, store, "soft_vote"), three)
    proc = run_main(
        "fillsense.robustness",
        str(fusion_runs["soft_vote"]),
        str(three),
        "--corrupt",
        "tactile",
        "--out",
        str(tmp_path / "out"),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln.split() for ln in proc.stdout.splitlines() if ln.startswith("soft_vote")]
    gaussian = [ln for ln in lines if ln[3] == "gaussian" and ln[4] == "0.5"]
    assert sorted(ln[1] for ln in gaussian) == ["proprio+tactile", "proprio+tactile+vision"]
    two, three_ = (float(ln[5]) for ln in sorted(gaussian, key=lambda ln: ln[1]))
    acc = {
        d: [r for r in csv_rows(tmp_path / "out" / "robustness.csv") if r["modalities"] == d]
        for d in ("proprio+tactile", "proprio+tactile+vision")
    }
    for value, d in ((two, "proprio+tactile"), (three_, "proprio+tactile+vision")):
        (row,) = [r for r in acc[d] if r["corruption"] == "gaussian" and r["level"] == "0.5"]
        assert value == pytest.approx(100 * float(row["accuracy"]), abs=0.05)


def csv_rows(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))

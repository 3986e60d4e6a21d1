"""Exported strategies (``python -m fillsense.export``) give what the torch path gives: every
shipped kind, ONNX through onnxruntime and TorchScript through torch.jit, on the run's own
validation samples. Tolerance 1e-5 on probabilities in [0, 1]: the export computes the same
float32 operations, but onnxruntime's kernels (convolutions, GEMM, fused softmax) order
their sums differently, which moves a probability by a few float32 ulps (about 1e-7 here)
per layer; 1e-5 leaves room for the deepest path (the temporal GRU over a lift) while
catching any real difference (a lost temperature or normalisation moves them by > 1e-2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_cli, train_config
from fillsense.apps.export import main
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.data.datamodule import to_batch
from fillsense.deploy import FORMATS, SIDECAR, ExportedModel, ExportError, export_run
from fillsense.rundir.load import load_run

TOLERANCE = 1e-5
SHRINK = ["strategy.epochs=1"]
# (name, strategy, overrides): every shipped kind and stacking variant
KINDS = [
    ("vision", "vision", []),
    ("tactile", "tactile", []),
    ("proprio", "proprio", []),
    ("hard_vote", "hard_vote", []),
    ("soft_vote", "soft_vote", []),
    ("product_vote", "product_vote", []),
    ("mid_in_sample", "mid_fusion", ["stacking=in_sample"]),
    ("mid_cross_fit", "mid_fusion", []),
    ("mid_fold_mean", "mid_fusion", ["stacking.evaluate_with=fold_mean"]),
    ("sensor_fusion", "sensor_fusion", []),
    ("temporal", "temporal", []),
]


@pytest.fixture(scope="module")
def runs(tiny_cache_cfg, tmp_path_factory) -> dict[str, Path]:
    """One tiny run of each kind, lifts held out, sharing one store (one set of nets)."""
    d = tmp_path_factory.mktemp("export")
    out = {}
    for name, strategy, extra in KINDS:
        cfg = train_config(tiny_cache_cfg, d / "store", strategy, extra)
        run(cfg, d / name)
        out[name] = d / name
    return out


def _validation(run_dir: Path):
    """The run, its validation samples' cache values, and its validation lifts (cache rows in
    time order, positions into those values)."""
    trained = load_run(run_dir)
    dm = build_datamodule(trained.cfg.data, load=trained.modalities, device_cache="off")
    dm.setup("validate")
    rows = np.sort(dm.val_rows)
    values = {m: np.asarray(dm.arrays[m][rows]) for m in trained.modalities}
    position = {int(r): i for i, r in enumerate(rows)}
    lifts = [np.array([position[int(r)] for r in lift]) for lift in dm.lifts(rows)]
    return trained, values, lifts


def _images(trained) -> list[str]:
    return [m for m in trained.modalities if len(trained.info["dims"][m]) == 3]


def _compare(trained, values: dict, lifts: list, exported: ExportedModel) -> None:
    n = len(next(iter(values.values())))
    # half the samples with their first sense failed: the masked path is exported too
    present = {trained.modalities[0]: np.arange(n) % 2 == 0} if len(trained.modalities) > 1 else {}
    masks = {m: torch.from_numpy(p) for m, p in present.items()}
    batch = to_batch(values, trained.norm, _images(trained))
    batch |= {f"present/{m}": p for m, p in masks.items()}
    with torch.no_grad():
        if not exported.sequential:
            want = trained.module.evaluate(batch)
            scores, pred = exported(values, present)
            np.testing.assert_allclose(scores, want.scores.numpy(), rtol=0, atol=TOLERANCE)
            sure = np.sort(want.scores.numpy(), 1)
            sure = sure[:, -1] - sure[:, -2] > 2 * TOLERANCE  # an argmax a rounding cannot flip
            assert (pred[sure] == want.pred.numpy()[sure]).all()
            return
        for lift in lifts:  # the step, sample by sample, against the whole lift at once
            part = {k: v[lift] for k, v in batch.items()}
            want = trained.module.evaluate(part).scores.numpy()
            state, got = exported.initial_state(1), []
            for i in lift:
                step = {m: values[m][i : i + 1] for m in values}
                mask = {m: p[i : i + 1] for m, p in present.items()}
                scores, _, state = exported.step(step, state, mask)
                got.append(scores[0])
            np.testing.assert_allclose(np.stack(got), want, rtol=0, atol=TOLERANCE)


@pytest.mark.slow
@pytest.mark.parametrize("name", [k[0] for k in KINDS])
def test_onnx_and_torchscript_give_the_torch_path(runs, name, tmp_path):
    trained, values, lifts = _validation(runs[name])
    for fmt in ("onnx", "torchscript"):
        sidecar = export_run(trained, fmt, tmp_path / fmt)
        # one file and its sidecar: ONNX's weights inside, no external data file beside
        assert sorted(p.name for p in (tmp_path / fmt).iterdir()) == sorted([FORMATS[fmt], SIDECAR])
        meta = json.loads(sidecar.read_text())
        assert meta["class_names"] == trained.class_names
        assert [s["name"] for s in meta["senses"]] == trained.modalities
        assert meta["run"]["key"] and meta["run"]["strategy"] == trained.info["strategy"]
        assert meta["data"]["held"]["method"] and meta["data"]["preprocess"]["image_size"]
        assert meta["sequential"] == (name == "temporal")
        _compare(trained, values, lifts, ExportedModel(tmp_path / fmt))


@pytest.mark.slow
def test_the_export_command_and_its_errors(runs, tmp_path, capsys):
    out = tmp_path / "ts"
    proc = run_cli(
        "fillsense.export", str(runs["soft_vote"]), "--format", "torchscript", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "model.pt").exists() and (out / "model.json").exists()
    meta = json.loads((out / "model.json").read_text())
    senses = [s["name"] for s in meta["senses"]]
    assert meta["inputs"] == [*senses, *(f"present_{m}" for m in senses)]
    assert main([str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "no trained run" in capsys.readouterr().err
    exported = ExportedModel(out)
    with pytest.raises(ExportError, match="missing"):
        exported({})
    with pytest.raises(ExportError, match="no model.json"):
        ExportedModel(tmp_path)

"""The LightningDataModule: splits, normalisation, batches."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hydra.utils import instantiate

from fillsense.data import FillDataModule, build_datamodule
from fillsense.ingest import DataConfigError, parse_data_config


def _dm(cfg: dict, **changes) -> FillDataModule:
    dm = instantiate(cfg | changes, _convert_="all")
    dm.prepare_data()
    dm.setup("fit")
    return dm


def test_recording_split_keeps_lifts_whole_and_every_class_in_val(
    tiny_cache_cfg: dict, tmp_path: Path
):
    dm = _dm(tiny_cache_cfg)
    train = set(dm.recordings[dm.train_rows])
    val = set(dm.recordings[dm.val_rows])
    assert train and val and not train & val
    assert set(dm.labels[dm.val_rows]) == set(range(7)) == set(dm.labels[dm.train_rows])
    same = _dm(tiny_cache_cfg)
    other = _dm(tiny_cache_cfg, seed=1)
    assert np.array_equal(same.val_rows, dm.val_rows)
    assert not np.array_equal(other.val_rows, dm.val_rows)
    dm.save_split(tmp_path / "split.json")
    saved = json.loads((tmp_path / "split.json").read_text())
    assert saved["val"] == dm.val_rows.tolist() and saved["method"] == "recording"
    assert saved["val_recordings"] == sorted(val)


def test_sample_split_is_the_papers_80_20(tiny_cache_cfg: dict):
    dm = _dm(
        tiny_cache_cfg,
        split={"method": "sample", "val_fraction": 0.2, "group": None, "folds": None, "fold": 0},
    )
    n = len(dm.index)
    assert len(dm.val_rows) == round(0.2 * n)
    assert len(set(dm.train_rows) | set(dm.val_rows)) == n
    # the paper's split puts frames of one lift on both sides
    assert set(dm.recordings[dm.train_rows]) & set(dm.recordings[dm.val_rows])


def test_batches_are_normalised_with_training_statistics(tiny_cache_cfg: dict):
    dm = _dm(tiny_cache_cfg, batch_size=1000)
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == {"vision", "tactile", "proprio", "label", "index"}
    n = len(dm.train_rows)
    assert batch["vision"].shape == (n, 3, 64, 64) and batch["tactile"].shape == (n, 15)
    assert batch["proprio"].shape == (n, 69) and batch["label"].dtype.is_floating_point is False
    assert np.allclose(batch["tactile"].mean(0).numpy(), 0, atol=1e-4)
    assert np.allclose(batch["proprio"].std(0).numpy()[batch["proprio"].std(0) > 0], 1, atol=1e-2)
    val = next(iter(dm.val_dataloader()))
    assert sorted(val["index"].tolist()) == sorted(dm.val_rows.tolist())
    # rows come back with their own labels
    assert np.array_equal(val["label"].numpy(), dm.labels[val["index"].numpy()])
    raw = np.load(dm.cache / "tactile.npy", mmap_mode="r")[val["index"].numpy()]
    mean, std = dm.norm["tactile"]
    assert np.allclose(val["tactile"].numpy(), (raw - mean) / std, atol=1e-5)


def test_only_the_modalities_a_strategy_loads_are_served(tiny_cache_cfg: dict):
    dm = _dm(tiny_cache_cfg, load=["tactile"])
    assert set(dm.arrays) == {"tactile"}
    assert set(next(iter(dm.val_dataloader()))) == {"tactile", "label", "index"}
    assert dm.dims == {"tactile": (15,)} and dm.num_classes == 7
    cfg = tiny_cache_cfg | {
        "modalities": ["tactile", "proprio"],
        "sync": tiny_cache_cfg["sync"] | {"lead": None},
    }
    with pytest.raises(DataConfigError, match=r"\['vision'\] are needed.*add them"):
        FillDataModule(parse_data_config(cfg), load=["vision"])


def test_a_new_split_method_is_one_splitter_in_one_place(tiny_cache_cfg: dict, monkeypatch):
    """A toy split method (each class's latest take held out), registered once: the outer
    split, an inner set, the folds and the selection's plan all follow its rule; an unknown
    method is an error naming the key and the methods there are."""
    from fillsense.data import splits
    from fillsense.strategies.unimodal_training import selection_plan
    from fillsense.utils.compose import compose_config

    class LatestTake(splits.Splitter):
        method, unit, keeps_lifts_whole = "latest_take", "recording", True

        def units(self, rows):
            return self.table.recordings[rows]

        def _holdout(self, rows, fraction, seed):
            recs, labels = self.table.recordings[rows], self.labels[rows]
            latest = {c: max(recs[labels == c]) for c in np.unique(labels)}
            return np.flatnonzero([r == latest[c] for r, c in zip(recs, labels, strict=True)])

    monkeypatch.setitem(splits.SPLITTERS, "latest_take", LatestTake)
    dm = _dm(
        tiny_cache_cfg,
        split={
            "method": "latest_take",
            "val_fraction": 0.2,
            "group": None,
            "folds": None,
            "fold": 0,
        },
    )
    by_class = {}
    for r, c in zip(dm.recordings, dm.labels, strict=True):
        by_class.setdefault(c, set()).add(r)
    assert set(dm.recordings[dm.val_rows]) == {max(recs) for recs in by_class.values()}
    assert dm.split_info()["method"] == "latest_take"
    # one take per class is left for training: an inner set would take them all
    with pytest.raises(DataConfigError, match="by latest_take .* left an empty side"):
        dm.splitter.holdout(dm.train_rows, 0.2, seed=0, what="inner split")
    folds = dm.splitter.folds(dm.train_rows, 2, seed=0, knob="stacking.folds")
    assert sorted(np.concatenate(folds).tolist()) == dm.train_rows.tolist()
    assert not set(dm.recordings[folds[0]]) & set(dm.recordings[folds[1]])  # whole takes
    ucfg = compose_config("train", []).unimodal.tactile
    assert selection_plan(dm, ucfg, dm.train_rows, "unimodal.tactile.selection", warn=False) == {
        "fallback": "paper"
    }
    known = r"data.split.method must be one of \['group', 'latest_take'"
    with pytest.raises(DataConfigError, match=known):
        build_datamodule(
            tiny_cache_cfg
            | {
                "split": {
                    "method": "fold",
                    "val_fraction": 0.2,
                    "group": None,
                    "folds": None,
                    "fold": 0,
                }
            }
        )

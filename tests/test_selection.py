"""Model selection on an inner validation split, temperature scaling, the product vote,
learning curves of the store's nets, and keys from content (issue #12)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import train_config
from fillsense.config import compose_config
from fillsense.data import build_datamodule
from fillsense.ingest import cache_key, ingest, ingest_settings, parse_data_config
from fillsense.nets import build_mlp
from fillsense.reliability import RELIABILITY_KEYS, pooled_ece
from fillsense.strategies.build import StrategyError
from fillsense.strategies.calibration import TemperatureScaled, calibration, ece, fit_temperature
from fillsense.strategies.modules import VoteModule
from fillsense.strategies.voting import product_vote, soft_vote
from fillsense.train import run


@pytest.mark.parametrize("method", ["recording", "sample"])
def test_the_inner_split_is_carved_from_the_training_split_by_the_outer_rule(known_answer, method):
    data = {**known_answer["data"], "seed": 0, "split": {"method": method, "val_fraction": 0.2}}
    dm = build_datamodule(data, load=["tactile"])
    dm.setup("fit")
    fit, inner = dm.inner_split(dm.train_rows, 0.25, seed=5)
    assert len(fit) and len(inner)
    assert sorted(np.concatenate([fit, inner]).tolist()) == sorted(dm.train_rows.tolist())
    assert not set(inner.tolist()) & set(dm.val_rows.tolist())  # the outer split untouched
    if method == "recording":
        inner_recs = set(dm.recordings[inner])
        assert not inner_recs & set(dm.recordings[fit])  # whole lifts to one side
        # stratified: every class with >= 2 training lifts gives one to the inner set
        for c in np.unique(dm.labels[dm.train_rows]):
            recs = set(dm.recordings[dm.train_rows][dm.labels[dm.train_rows] == c])
            if len(recs) >= 2:
                assert recs & inner_recs, c
    again = dm.inner_split(dm.train_rows, 0.25, seed=5)
    assert all(np.array_equal(a, b) for a, b in zip((fit, inner), again, strict=True))


def test_temperature_scaling_recovers_a_known_temperature():
    g = torch.Generator().manual_seed(0)
    logits = 3 * torch.randn(4000, 5, generator=g)
    labels = torch.multinomial((logits / 2.5).softmax(-1), 1, generator=g).squeeze(1)
    t = fit_temperature(logits, labels)
    assert t == pytest.approx(2.5, rel=0.1)
    assert ece((logits / t).softmax(-1), labels) < ece(logits.softmax(-1), labels)
    net = TemperatureScaled(torch.nn.Identity())
    net.temperature.fill_(t)
    torch.testing.assert_close(net(logits), logits / t)
    assert "temperature" in net.state_dict()


def test_the_ece_floor_is_what_a_calibrated_predictor_measures():
    """Labels drawn from the predicted probabilities (calibrated by construction): the mean
    ECE over draws is the floor computed from the bins alone, which shrinks with the sample
    count; an over-confident predictor on the same labels is far above its floor."""
    g = torch.Generator().manual_seed(0)
    floors = {}
    for n in (300, 1200):
        measured, floor, over = [], [], []
        for _ in range(40):
            probs = (1.5 * torch.randn(n, 7, generator=g)).softmax(-1)
            labels = torch.multinomial(probs, 1, generator=g).squeeze(1)
            c = calibration(probs, labels)
            measured.append(c["ece"])
            floor.append(c["ece_floor"])
            bins = c["reliability"]
            assert pooled_ece(*(bins[k] for k in RELIABILITY_KEYS)) == pytest.approx(
                c["ece"], abs=1e-3
            )
            sharp = calibration((probs.log() * 3).softmax(-1), labels)
            over.append(sharp["ece"] - sharp["ece_floor"])
        assert np.mean(measured) == pytest.approx(np.mean(floor), abs=0.01), n
        assert min(over) > 0.15
        floors[n] = np.mean(floor)
    assert 0.05 < floors[300] < 0.09 and floors[1200] < 0.6 * floors[300]


def test_product_vote_is_the_posterior_of_independent_senses():
    """Two senses, class-conditionally independent: p(c | a, b) ~ p(c | a) p(c | b) / p(c)."""
    prior = torch.tensor([0.5, 0.3, 0.2])
    lik_a = torch.tensor([[0.1, 0.6, 0.3]])  # p(a | c)
    lik_b = torch.tensor([[0.1, 0.2, 0.7]])  # p(b | c)
    post = lambda lik: (lik * prior) / (lik * prior).sum(-1, keepdim=True)  # noqa: E731
    truth = post(lik_a * lik_b)
    stacked = torch.stack([post(lik_a), post(lik_b)])
    fused = product_vote(stacked, prior.log())
    torch.testing.assert_close(fused, truth)
    # the sum of the posteriors picks another class here
    assert soft_vote(stacked).item() != fused.argmax(-1).item() == truth.argmax(-1).item()
    torch.testing.assert_close(product_vote(stacked[:1], prior.log()), stacked[0])  # one sense


def test_product_vote_without_a_sense_uses_the_remaining_ones():
    torch.manual_seed(0)
    nets = {m: build_mlp(in_dim=4, num_classes=3, hidden=[8]) for m in ("proprio", "tactile")}
    module = VoteModule(nets=nets, rule="product", prior=torch.tensor([0.5, 0.3, 0.2]))
    batch = {"tactile": torch.randn(6, 4), "proprio": torch.randn(6, 4), "label": torch.zeros(6)}
    full = module.evaluate(batch)
    gone = module.evaluate({k: v for k, v in batch.items() if k != "proprio"})
    torch.testing.assert_close(gone["probs"], nets["tactile"](batch["tactile"]).softmax(-1))
    assert torch.allclose(full["probs"].sum(-1), torch.ones(6))
    with pytest.raises(ValueError, match="prior"):
        VoteModule(nets=nets, rule="product")


def test_recipes_paper_stays_the_paper_and_selected_is_the_default():
    paper = compose_config("train", ["unimodal=paper"]).unimodal
    for m in ("vision", "tactile", "proprio"):
        assert "selection" not in paper[m] and "calibrate" not in paper[m]
        assert paper[m].optimizer._target_ == "torch.optim.Adam"
    assert [paper[m].epochs for m in ("vision", "tactile", "proprio")] == [10, 10, 50]
    default = compose_config("train", []).unimodal
    assert default.name == "selected"
    assert all(default[m].selection and default[m].calibrate for m in ("tactile", "proprio"))
    assert compose_config("train", ["experiment=paper"]).unimodal.name == "paper"


def test_bad_selection_keys_are_named(tiny_cache_cfg, tmp_path):
    with pytest.raises(StrategyError, match=r"unimodal.tactile.selection: .*unimodal=paper"):
        # the tiny data has one training lift per class: no inner split by recording
        run(
            train_config(tiny_cache_cfg, tmp_path, "tactile", ["unimodal=selected"]), tmp_path / "r"
        )
    for bad, key in (
        ("unimodal.tactile.selection.inner_fraction=1.5", "unimodal.tactile.selection.inner"),
        ("unimodal.tactile.selection.patience=0", "unimodal.tactile.selection.patience"),
        ("unimodal.tactile.selection.monitor=f1", "unimodal.tactile.selection.monitor"),
        ("~unimodal.tactile.selection", "unimodal.tactile.calibrate needs"),
    ):
        with pytest.raises(StrategyError, match=key):
            run(
                train_config(tiny_cache_cfg, tmp_path, "tactile", ["unimodal=selected", bad]),
                tmp_path / "r",
            )


def _scalars(run_dir: Path) -> dict[str, dict[str, list[float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for d in sorted((run_dir / "nets").iterdir()):
        acc = EventAccumulator(str(d))
        acc.Reload()
        out[d.name] = {t: [e.value for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    return out


@pytest.mark.slow
def test_store_nets_are_selected_calibrated_and_log_learning_curves(tiny_cache_cfg, tmp_path):
    store = tmp_path / "store"
    cfg = train_config(
        tiny_cache_cfg,
        store,
        "product_vote",
        [
            "unimodal=selected",
            "data.split.method=sample",
            "modalities=[tactile,proprio]",
            "unimodal.tactile.epochs=6",
            "unimodal.proprio.epochs=6",
        ],
    )
    metrics = run(cfg, tmp_path / "run")
    curves = _scalars(tmp_path / "run")
    selected = {n: t for n, t in curves.items() if not n.endswith("_refit")}
    assert sorted(n.split("_")[0] for n in selected) == ["proprio", "tactile"]
    for name, tags in selected.items():
        epochs = len(tags["train/loss"])
        assert 1 <= epochs <= 6
        assert len(tags["inner/loss"]) == len(tags["inner/accuracy"]) == epochs, name
        assert tags["selection/temperature"][0] > 0
        # refit on the whole training split for the selected epochs: its own curve
        refit = curves[f"{name}_refit"]
        assert len(refit["train/loss"]) == tags["selection/best_epoch"][0] + 1, name
        assert not any(t.startswith("inner/") for t in refit), name
    for pt in store.glob("*.pt"):
        state = torch.load(pt, weights_only=True)
        assert state["temperature"].item() != 1.0  # fitted, and stored with the net
    assert metrics["recipe"] == "selected"
    assert 0 <= metrics["ece"] <= 1 and metrics["nll"] > 0
    assert sum(metrics["reliability"]["count"]) == metrics["n_val"]
    assert set(metrics["modality_calibration"]) == {"proprio", "tactile"}
    # the run loads back with its prior and temperatures: robustness gives its accuracy,
    # and answers without a sense
    from fillsense.robustness import evaluate_run
    from fillsense.runs import load_run

    trained = load_run(tmp_path / "run")
    assert trained.module.log_prior.exp().sum().item() == pytest.approx(1.0)
    rows = evaluate_run(trained, ["tactile"])
    zero = [r for r in rows if r["level"] == 0.0 and r["corruption"] == "gaussian"]
    assert zero[0]["accuracy"] == pytest.approx(metrics["accuracy"], abs=1e-6)
    assert any(r["corruption"] == "missing" for r in rows)
    # the paper recipe trains its fixed epochs: no inner split, no temperature
    paper = train_config(tiny_cache_cfg, store, "tactile", ["data.split.method=sample"])
    run(paper, tmp_path / "paper")
    (name,) = [d.name for d in (tmp_path / "paper" / "nets").iterdir()]
    tags = _scalars(tmp_path / "paper")[name]
    assert len(tags["train/loss"]) == paper.unimodal.tactile.epochs
    assert "inner/loss" not in tags


def _copy_with_new_times(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, copy_function=shutil.copy)  # contents only, new mtimes
    for p in dst.rglob("*"):
        os.utime(p, ns=(1_500_000_000_000_000_000, 1_500_000_000_000_000_000))
    return dst


@pytest.mark.slow
def test_a_copy_of_the_dataset_elsewhere_gives_the_same_keys_and_metrics(tiny_dataset, tmp_path):
    from fillsense.config import data_config

    copy = _copy_with_new_times(tiny_dataset, tmp_path / "elsewhere" / "copy")
    keys, results = [], []
    for i, ds in enumerate((tiny_dataset, copy)):
        cfg = data_config(ds, tmp_path / f"cache{i}")
        keys.append(ingest(ingest_settings(parse_data_config(cfg)), progress=False).name)
        c = compose_config(
            "train",
            [
                "strategy=tactile",
                f"data.dataset_dir={ds}",
                f"data.cache_dir={tmp_path / f'cache{i}'}",
                f"store_dir={tmp_path / f'store{i}'}",
                "data.split.method=sample",  # the default recipe's inner split needs more lifts
                "unimodal.tactile.epochs=4",
                "~logger",
            ],
        )
        m = run(c, tmp_path / f"run{i}")
        # the results; the config (and its hash) name the folders, which differ
        results.append({k: v for k, v in m.items() if k not in ("config", "config_hash")})
    assert keys[0] == keys[1]
    assert json.dumps(results[0], sort_keys=True) == json.dumps(results[1], sort_keys=True)
    # the digests are remembered: a second plan reads no file again
    from fillsense.ingest.cache import FileDigests

    digests = FileDigests(tmp_path / "cache1" / "shards")
    assert len(digests.known) == sum(
        1 for p in copy.joinpath("recordings").rglob("*") if p.is_file()
    )
    # a changed file is a new key
    bag = next(copy.joinpath("recordings").rglob("*.mcap"))
    data = bytearray(bag.read_bytes())
    data[-100] ^= 0xFF
    bag.write_bytes(bytes(data))
    os.utime(bag, ns=(1_500_000_000_000_000_000, 1_500_000_000_000_000_000))
    settings = ingest_settings(parse_data_config(data_config(copy, tmp_path / "cache1")))
    assert cache_key(settings) != keys[1]


def test_report_calibration_section_and_reliability_diagram(tmp_path):
    """Runs of two recipes: one calibration row each (the recipe is a variant), the bins
    summed over seeds, a hard vote left out, one reliability diagram per row."""
    from fillsense.report import calibration_md, calibration_summary, reliability_plots

    def metrics(recipe, seed, strategy="tactile", ece_=0.1):
        return {
            "run_dir": f"{recipe}/{strategy}/{seed}",
            "strategy": strategy,
            "modalities": [strategy] if strategy == "tactile" else ["proprio", "tactile"],
            "seed": seed,
            "split": "recording",
            "config": {"unimodal.name": recipe, "seed": seed},
            "ece": None if strategy == "hard_vote" else ece_,
            "nll": 1.0,
            "reliability": None
            if strategy == "hard_vote"
            else {"count": [0, 2, 3], "confidence_sum": [0, 0.8, 2.4], "correct": [0, 1, 3]},
            "modality_calibration": {},
        }

    runs = [metrics(r, s, ece_=0.1 * (s + 1)) for r in ("paper", "selected") for s in (0, 1)]
    runs += [metrics("selected", 0, "hard_vote")]
    summary = calibration_summary(runs)
    assert [(c["strategy"], c["variant"]) for c in summary] == [
        ("tactile", "unimodal.name=paper"),
        ("tactile", "unimodal.name=selected"),
    ]
    assert summary[0]["ece"] == pytest.approx(0.15)
    assert summary[0]["bins"]["count"].tolist() == [0, 4, 6]
    # the pooled bins: |2 - 1.6| + |6 - 4.8| over 10 samples
    assert summary[0]["pooled_ece"] == pytest.approx(0.16)
    assert (
        summary[0]["n_samples"] == 10 and 0 < summary[0]["pooled_floor"] < summary[0]["ece_floor"]
    )
    md = "\n".join(calibration_md(summary))
    assert "unimodal.name=selected" in md and "0.150" in md and "hard_vote" not in md
    written = reliability_plots(tmp_path, summary)
    assert len(written) == 2 and all((tmp_path / w).stat().st_size > 5000 for w in written)


@pytest.mark.slow
def test_stacking_fold_nets_train_as_the_whole_split_net_was_selected(tiny_cache_cfg, tmp_path):
    """Under a selecting recipe the cross-fit fold nets are not selected again on their own
    folds: they train for the epochs the net of the whole training split kept, with its
    temperature."""
    import json

    store = tmp_path / "store"
    cfg = train_config(
        tiny_cache_cfg,
        store,
        "mid_fusion",
        [
            "unimodal=selected",
            "data.split.method=sample",
            "modalities=[tactile,proprio]",
            "strategy.folds=2",
            "strategy.epochs=2",
            "unimodal.tactile.epochs=6",
            "unimodal.proprio.epochs=6",
        ],
    )
    run(cfg, tmp_path / "run")
    infos = {p.stem: json.loads(p.read_text()) for p in store.glob("*.json")}
    wholes = {k: i for k, i in infos.items() if i["fold"] is None}
    folds = {k: i for k, i in infos.items() if i["fold"] is not None}
    assert sorted(i["modality"] for i in wholes.values()) == ["proprio", "tactile"]
    assert len(folds) == 4
    curves = _scalars(tmp_path / "run")
    for key, info in folds.items():
        whole = info["as_selected_for"]["net"]
        chosen = wholes[whole]["selected"]
        assert info["as_selected_for"]["epochs"] == chosen["epochs"] == chosen["best_epoch"] + 1
        t_whole = torch.load(store / f"{whole}.pt", weights_only=True)["temperature"]
        assert torch.load(store / f"{key}.pt", weights_only=True)["temperature"] == t_whole
        (name,) = [n for n in curves if n.endswith(key[:8])]
        assert len(curves[name]["train/loss"]) == chosen["epochs"]
        assert not any(t.startswith("inner/") for t in curves[name])

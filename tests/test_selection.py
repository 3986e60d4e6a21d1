"""Model selection on an inner validation split, temperature scaling, the product vote,
learning curves of the store's nets, and keys from content (issue #12)."""

from __future__ import annotations

import functools
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import event_writers, net_curves, train_config
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.ingest import cache_key, ingest, ingest_settings, parse_data_config
from fillsense.nets import build_mlp
from fillsense.strategies.calibration import TemperatureScaled, calibration, ece, fit_temperature
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import VoteInference
from fillsense.strategies.store import LOGS
from fillsense.strategies.voting import ProductVote, class_prior, product_vote, soft_vote
from fillsense.utils.compose import compose_config
from fillsense.utils.reliability import RELIABILITY_KEYS, pooled_ece


@pytest.mark.parametrize("method", ["recording", "sample"])
def test_the_inner_split_is_carved_from_the_training_split_by_the_outer_rule(known_answer, method):
    data = {
        **known_answer["data"],
        "seed": 0,
        "split": {"method": method, "val_fraction": 0.2, "group": None, "folds": None, "fold": 0},
    }
    dm = build_datamodule(data, load=["tactile"])
    dm.setup("fit")
    fit, inner = dm.splitter.holdout(dm.train_rows, 0.25, seed=5)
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
    again = dm.splitter.holdout(dm.train_rows, 0.25, seed=5)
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


def test_the_expected_ece_is_what_a_calibrated_predictor_measures_on_average():
    """Labels drawn from the predicted probabilities (calibrated by construction): the mean
    ECE over draws is the expected ECE computed from the bins alone, which shrinks with the
    sample count, and about 95 % of the draws are inside the run's band; an over-confident
    predictor on the same labels is far over its band."""
    g = torch.Generator().manual_seed(0)
    expected = {}
    for n in (300, 1200):
        measured, mean, inside, over = [], [], [], []
        for _ in range(40):
            probs = (1.5 * torch.randn(n, 7, generator=g)).softmax(-1)
            labels = torch.multinomial(probs, 1, generator=g).squeeze(1)
            c = calibration(probs, labels, against_calibrated=True)
            measured.append(c["ece"])
            mean.append(c["ece_expected"])
            low, high = c["ece_band"]
            assert low < c["ece_expected"] < high
            inside.append(c["ece"] <= high)
            bins = c["reliability"]
            assert pooled_ece(*(bins[k] for k in RELIABILITY_KEYS)) == pytest.approx(
                c["ece"], abs=1e-3
            )
            sharp = calibration((probs.log() * 3).softmax(-1), labels, against_calibrated=True)
            over.append(sharp["ece"] - sharp["ece_band"][1])
        assert np.mean(measured) == pytest.approx(np.mean(mean), abs=0.01), n
        assert np.mean(inside) >= 0.85  # 95 % of 40 draws: 38, with room for chance
        assert min(over) > 0.1
        expected[n] = np.mean(mean)
    assert 0.05 < expected[300] < 0.09 and expected[1200] < 0.6 * expected[300]


def _candidates_fit(
    nets,
    epochs: int,
    patience: int,
    min_delta: float = 0.0,
    settings: list | None = None,
    lr: float = 0.01,
):

    from fillsense.strategies.search import CandidatesModule, InnerSelection, fold_loaders

    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(64, 4, generator=g), torch.randint(0, 3, (64,), generator=g)
    batches = torch.utils.data.DataLoader(  # the batches as they are
        [
            {"tactile": x[i : i + 32], "label": y[i : i + 32], "index": torch.arange(i, i + 32)}
            for i in range(0, 64, 32)
        ],
        batch_size=None,
    )
    module = CandidatesModule(
        nets=nets,
        modality="tactile",
        optimizer=functools.partial(torch.optim.AdamW, lr=lr, weight_decay=0.01),
        step_rows=16,
        group_settings=settings,
    )
    selection = InnerSelection(len(nets), "loss", patience, min_delta, [False] * len(nets))
    trainer = _bare_fit(module, [selection], fold_loaders([batches], [batches]), epochs, 2)
    return selection.fits, x, y, trainer


def _bare_fit(module, callbacks: list, loaders: tuple, epochs: int, sanity_steps: int):
    """``module`` fitted on ``loaders`` (training, validation) with nothing but
    ``callbacks``: the trainer."""
    import lightning as L

    trainer = L.Trainer(
        max_epochs=epochs,
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=sanity_steps,
    )
    trainer.fit(module, train_dataloaders=loaders[0], val_dataloaders=loaders[1])
    return trainer


def test_candidates_train_side_by_side_as_each_would_alone():
    """Capacities fitted in one Lightning fit: each candidate ends where it would alone
    (its own gradient from the summed loss, its own AdamW state and settings: the linear
    one's larger lr, the others' shared), its inner logits kept for every epoch (none from
    the sanity check) and its weights left at its best epoch."""
    import copy

    torch.manual_seed(0)
    nets = [build_mlp(in_dim=4, num_classes=3, hidden=h) for h in ([8], [], [6, 5])]
    settings = [{}, {"lr": 0.05}, {}]
    alone = [copy.deepcopy(n) for n in nets]
    initial = [copy.deepcopy(n) for n in nets]
    fits, x, y, _ = _candidates_fit(nets, epochs=4, patience=10, settings=settings)
    for net, single, fit, start, own_settings in zip(
        nets, alone, fits, initial, settings, strict=True
    ):
        # trained, each of its weight tensors: AdamW moves a weight by about lr (1e-2) a
        # step, at least 4 steps to its best epoch; 1e-3 is far above any rounding (1e-5)
        pairs = zip(net.parameters(), start.parameters(), strict=True)
        assert all(float((a - b).abs().max()) > 1e-3 for a, b in pairs)
        # alone, with its lr the optimizer's own
        (own,), _, _, _ = _candidates_fit([single], 4, 10, lr=own_settings.get("lr", 0.01))
        # the same rows, steps and updates: equal up to float rounding (other kernels may
        # sum a stacked batch's rows in another order), ~1e-7 on weights of ~0.5
        for a, b in zip(net.state_dict().values(), single.state_dict().values(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
        assert len(fit.logits) == fit.epochs_run == 4
        torch.testing.assert_close(fit.logits[-1], own.logits[-1], rtol=0, atol=1e-5)
        assert fit.labels.tolist() == y.tolist()  # class indices, not floats
        net.eval()
        with torch.no_grad():
            torch.testing.assert_close(net(x), fit.logits[fit.best_epoch])  # its best epoch
            assert fit.best_value == pytest.approx(calibration(net(x).softmax(-1), y)["nll"])


def test_each_candidate_stops_early_and_the_fit_when_all_have():
    torch.manual_seed(0)
    nets = [build_mlp(in_dim=4, num_classes=3, hidden=h) for h in ([8], [])]
    # no improvement can beat a min_delta of 10 nats: each stops after patience 2 epochs
    fits, _, _, trainer = _candidates_fit(nets, epochs=20, patience=2, min_delta=10.0)
    assert [f.best_epoch for f in fits] == [0, 0] and [f.epochs_run for f in fits] == [3, 3]
    assert trainer.current_epoch == 3  # stopped long before max_epochs


def _folds_fit(folds: list[tuple[torch.Tensor, torch.Tensor]], hidden: list, epochs: int):
    """``hidden``'s candidates fitted on each fold (its rows, each its own inner rows too) in
    one fit: each fold's CandidateFits and nets, and the optimizer's per-parameter steps."""

    from fillsense.strategies.search import CandidatesModule, InnerSelection, fold_loaders

    def reads(x, y):  # reads of 32 rows, stepped 16 at a time
        return torch.utils.data.DataLoader(
            [
                {"tactile": x[i : i + 32], "label": y[i : i + 32], "index": torch.arange(i, i + 32)}
                for i in range(0, len(y), 32)
            ],
            batch_size=None,
        )

    nets, selections, n = [], [], len(hidden)
    for j in range(len(folds)):
        for h in hidden:
            torch.manual_seed(len(h))  # a candidate starts alike in every fold
            nets.append(build_mlp(in_dim=4, num_classes=3, hidden=h))
        places = list(range(j * n, (j + 1) * n))
        selections.append(InnerSelection(n, "loss", 2, 0.0, [False] * n, nets=places, fold=j))
    module = CandidatesModule(
        nets=nets,
        modality="tactile",
        optimizer=functools.partial(torch.optim.AdamW, lr=0.05, weight_decay=0.01),
        step_rows=16,
        folds=[j for j in range(len(folds)) for _ in hidden],
    )
    loaders = fold_loaders([reads(*f) for f in folds], [reads(*f) for f in folds])
    opt = _bare_fit(module, selections, loaders, epochs, 0).optimizers[0]
    steps = [int(opt.state[next(net.parameters())]["step"]) for net in nets]
    return [(s.fits, nets[j * n : (j + 1) * n]) for j, s in enumerate(selections)], steps


def test_the_folds_fitted_at_once_train_as_each_fold_alone():
    """Every fold's candidates in one fit (``folds_at_once``): each net ends where its fold's
    fit alone leaves it, though the folds' reads hold other numbers of steps (a fold sits out
    the steps it has no rows for) and its nets stop at other epochs."""
    g = torch.Generator().manual_seed(3)
    folds = [
        (torch.randn(m, 4, generator=g), torch.randint(0, 3, (m,), generator=g))
        for m in (96, 56)  # 6 steps an epoch, 4
    ]
    hidden = [[8], [], [6, 5]]
    together, steps = _folds_fit(folds, hidden, epochs=12)
    per_net = [steps[j * 3 : (j + 1) * 3] for j in range(2)]
    for j, fold in enumerate(folds):
        (alone,), steps_alone = _folds_fit([fold], hidden, epochs=12)
        # Counts of steps and epochs, decided by comparing an epoch's inner loss with the
        # best so far: two paths could decide otherwise only if a loss lay within float
        # rounding (1e-7) of the best, against per-epoch changes of 1e-3 and more here.
        assert per_net[j] == steps_alone  # no update without rows, none missed
        for (fit, net), own, own_net in zip(zip(*together[j], strict=True), *alone, strict=True):
            assert (fit.best_epoch, fit.epochs_run) == (own.best_epoch, own.epochs_run)
            # the same steps on the same rows; other batch shapes in the stacked loss may
            # round otherwise (~1e-7 a step, as in test_candidates_train_side_by_side...)
            torch.testing.assert_close(fit.logits[-1], own.logits[-1], rtol=0, atol=1e-5)
            for a, b in zip(net.state_dict().values(), own_net.state_dict().values(), strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    # not a trivial case: the folds took other numbers of steps, and some net stopped early
    assert per_net[0] != per_net[1]
    assert min(f.epochs_run for fits, _ in together for f in fits) < 12


def test_the_lift_wise_expected_ece_is_what_a_calibrated_net_with_lift_errors_measures():
    """Frames of a lift right or wrong together, calibrated frame by frame: their mean ECE is
    the lift-wise expected ECE, far above the independent samples' expected ECE; independent
    draws measure the latter. The lift bootstrap interval holds the measured ECE."""
    from fillsense.utils.reliability import (
        ece_of,
        expected_ece,
        lift_bootstrap,
        lift_wise_calibrated_ece,
    )

    rng = np.random.default_rng(1)
    lifts = np.repeat(np.arange(40), 25)  # 40 lifts of 25 frames
    conf = np.clip(rng.uniform(0.3, 0.9, 40)[lifts] + rng.normal(0, 0.03, len(lifts)), 0, 1)
    together, alone = [], []
    for _ in range(60):
        together.append(ece_of(conf, rng.random(40)[lifts] < conf))
        alone.append(ece_of(conf, rng.random(len(conf)) < conf))
    lift_wise = lift_wise_calibrated_ece(conf, lifts).expected
    idx = np.clip(np.ceil(conf * 15).astype(int) - 1, 0, 14)
    independent = expected_ece(np.bincount(idx, minlength=15), np.bincount(idx, conf, 15))
    assert np.mean(together) == pytest.approx(lift_wise, rel=0.15)
    assert np.mean(alone) == pytest.approx(independent, rel=0.15)
    assert lift_wise > 2 * independent
    correct = rng.random(40)[lifts] < conf
    lo, hi = lift_bootstrap(conf, correct, lifts)
    assert lo <= ece_of(conf, correct) <= hi and hi - lo > 0.02
    # the torch ECE of the runs and this one bin alike (the first class the most probable)
    top = np.clip(conf, 0.41, 0.99)  # off the bin edges (torchmetrics closes bins left)
    probs = torch.from_numpy(np.stack([top, (1 - top) / 2, (1 - top) / 2], 1)).float()
    labels = torch.from_numpy((~correct).astype(np.int64))
    assert ece(probs, labels) == pytest.approx(ece_of(probs[:, 0].numpy(), correct), abs=1e-5)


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
    module = VoteInference(nets, ProductVote(), prior=torch.tensor([0.5, 0.3, 0.2]))
    batch = {"tactile": torch.randn(6, 4), "proprio": torch.randn(6, 4), "label": torch.zeros(6)}
    full = module.evaluate(batch)
    gone = module.evaluate({k: v for k, v in batch.items() if k != "proprio"})
    torch.testing.assert_close(gone.scores, nets["tactile"](batch["tactile"]).softmax(-1))
    assert torch.allclose(full.scores.sum(-1), torch.ones(6))
    with pytest.raises(ValueError, match="prior"):
        VoteInference(nets, ProductVote())


def test_a_class_absent_from_training_does_not_outvote_confident_senses(caplog):
    """A class in class_names with no training row gets an add-one prior, small but not zero:
    dividing by it n-1 times no longer hands it the vote against three confident senses."""
    names = ["empty", "half", "full"]
    labels = np.array([0] * 40 + [1] * 40)  # no "full" lift in the training split
    with caplog.at_level("WARNING", logger="fillsense.strategies.voting"):
        prior = class_prior(labels, names)
    torch.testing.assert_close(prior, torch.tensor([41, 41, 1], dtype=torch.float64) / 83)
    (warning,) = [r.getMessage() for r in caplog.records]
    assert "'full'" in warning and "'half'" not in warning and "'empty'" not in warning
    nets = {m: torch.nn.Identity() for m in ("proprio", "tactile", "vision")}  # logits in
    module = VoteInference(nets, ProductVote(), prior=prior)
    confident = torch.tensor([[0.9, 0.09, 0.01]]).log()
    assert module.evaluate({m: confident for m in nets}).pred.tolist() == [0]
    caplog.clear()
    with caplog.at_level("WARNING", logger="fillsense.strategies.voting"):
        class_prior(np.array([0, 1, 2, 2]), names)
    assert not caplog.records  # every class seen: nothing to say
    with pytest.raises(ValueError, match="prior"):  # a zero prior would win every vote
        VoteInference(nets, ProductVote(), prior=torch.tensor([0.5, 0.5, 0.0]))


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
    for bad, key in (
        ("unimodal.tactile.selection.inner_fraction=1.5", "unimodal.tactile.selection.inner"),
        ("unimodal.tactile.selection.patience=0", "unimodal.tactile.selection.patience"),
        ("unimodal.tactile.selection.folds=0", "unimodal.tactile.selection.folds"),
        ("unimodal.tactile.selection.monitor=f1", "unimodal.tactile.selection.monitor"),
        ("unimodal.tactile.selection.capacity=[3]", "unimodal.tactile.selection.capacity"),
        ("unimodal.tactile.folds_at_once=2", "unimodal.tactile.folds_at_once must be true"),
        ("~unimodal.tactile.selection", "unimodal.tactile.calibrate needs"),
    ):
        with pytest.raises(StrategyError, match=key):
            run(
                train_config(tiny_cache_cfg, tmp_path, "tactile", ["unimodal=selected", bad]),
                tmp_path / "r",
            )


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
            # one inner set (k folds: test_k_fold_selection_refits_for_the_folds_mean_epochs)
            "unimodal.tactile.selection.folds=1",
            "unimodal.proprio.selection.folds=1",
            # one capacity (choosing among several: test_selection_chooses_the_capacity...)
            "unimodal.tactile.selection.capacity=null",
            "unimodal.proprio.selection.capacity=null",
        ],
    )
    metrics = run(cfg, tmp_path / "run")
    # the nets' curves are the store's, a log root of their own: the run directory holds
    # the run's events alone, so that TensorBoard on a sweep lists its jobs
    assert not (tmp_path / "run" / "nets").exists()
    assert not list((tmp_path / "run").glob("*/events.out.tfevents.*"))
    curves = net_curves(store / LOGS)
    selected = {n: t for n, t in curves.items() if not n.endswith("_refit")}
    assert sorted(n.split("_")[0] for n in selected) == ["proprio", "tactile"]
    for name, tags in selected.items():
        epochs = len(tags["train/loss"])
        assert 1 <= epochs <= 6
        # the selection's fits: their validation is the inner rows'
        assert len(tags["inner/loss"]) == len(tags["inner/accuracy"]) == epochs, name
        assert tags["selection/temperature"][0] > 0
        # refit on the whole training split for the selected epochs: its own curve, with
        # its accuracy on the run's validation split every epoch
        refit = curves[f"{name}_refit"]
        assert len(refit["train/loss"]) == tags["selection/best_epoch"][0] + 1, name
        assert len(refit["val/accuracy"]) == len(refit["val/loss"]) == len(refit["train/loss"])
        assert all(0 <= a <= 1 for a in refit["val/accuracy"])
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
    from fillsense.apps.robustness import evaluate_run
    from fillsense.rundir.load import load_run

    trained = load_run(tmp_path / "run")
    assert trained.module.model.log_prior.exp().sum().item() == pytest.approx(1.0)
    rows = evaluate_run(trained, ["tactile"])
    zero = [r for r in rows if r["level"] == 0.0 and r["corruption"] == "gaussian"]
    assert zero[0]["accuracy"] == pytest.approx(metrics["accuracy"], abs=1e-6)
    assert any(r["corruption"] == "missing" for r in rows)
    # the paper recipe trains its fixed epochs: no inner split, no temperature
    paper = train_config(tiny_cache_cfg, store, "tactile", ["data.split.method=sample"])
    before = {d.name for d in (store / LOGS).iterdir()}
    run(paper, tmp_path / "paper")
    (name,) = {d.name for d in (store / LOGS).iterdir()} - before
    tags = net_curves(store / LOGS, {name})[name]
    assert len(tags["train/loss"]) == paper.unimodal.tactile.epochs
    assert len(tags["val/accuracy"]) == paper.unimodal.tactile.epochs
    assert "inner/loss" not in tags


def test_k_fold_selection_holds_out_every_training_row_once_by_the_outer_rule(known_answer):
    assert known_answer["data"]["split"]["method"] == "recording"
    dm = build_datamodule({**known_answer["data"], "seed": 0}, load=["tactile"])
    dm.setup("fit")
    held = dm.splitter.folds(dm.train_rows, 3, 7, "selection.folds")
    splits = [(np.setdiff1d(dm.train_rows, h), h) for h in held]
    inner = np.concatenate([held for _, held in splits])
    assert sorted(inner.tolist()) == sorted(dm.train_rows.tolist())  # each row once
    for fit, held in splits:
        assert not set(dm.recordings[fit]) & set(dm.recordings[held])  # whole lifts
        assert set(dm.labels[held]) <= set(dm.labels[fit])  # a fold net saw every class
    # a class with one training lift cannot be held out and trained on at once: the plan
    # falls back to the paper recipe rather than deal folds that miss it
    from fillsense.strategies.unimodal_training import selection_plan

    rows = dm.train_rows
    lifts = np.unique(dm.recordings[rows][dm.labels[rows] == dm.labels[rows][0]])
    keep = rows[~np.isin(dm.recordings[rows], lifts[1:])]
    ucfg = compose_config("train", []).unimodal.tactile
    assert selection_plan(dm, ucfg, keep, "unimodal.tactile.selection") == {"fallback": "paper"}


@pytest.mark.slow
def test_k_fold_selection_refits_for_the_folds_mean_epochs(tiny_cache_cfg, tmp_path):
    store = tmp_path / "store"
    overrides = [
        "unimodal=selected",
        "data.split.method=sample",
        "unimodal.tactile.epochs=5",
        "unimodal.tactile.selection.patience=2",
        "unimodal.tactile.selection.folds=3",
        "unimodal.tactile.selection.capacity=null",
    ]
    before = event_writers()
    metrics = run(train_config(tiny_cache_cfg, store, "tactile", overrides), tmp_path / "run")
    assert event_writers() <= before  # the folds' and the selection's writers closed
    curves = net_curves(store / LOGS)
    (name,) = [n for n in curves if "_" not in n.removeprefix("tactile_")]
    folds = [curves[f"{name}_cv{i}of3"] for i in range(3)]
    best = curves[name]["selection/best_epoch"]
    assert len(best) == 3  # one step per fold
    for fold, b in zip(folds, best, strict=True):
        assert len(fold["inner/loss"]) == len(fold["train/loss"]) >= b + 1
    epochs = int(np.rint(np.mean(best) + 1))
    assert len(curves[f"{name}_refit"]["train/loss"]) == epochs
    (info,) = store.glob("*.json")
    selected = json.loads(info.read_text())["selected"]
    assert selected["epochs"] == epochs and selected["folds"] == 3
    assert selected["temperature"] > 0 and metrics["recipe"] == "selected"
    # the folds one fit after another: the same net under the same key (folds_at_once
    # changes no weight), selected alike
    apart = tmp_path / "apart"
    run(
        train_config(
            tiny_cache_cfg, apart, "tactile", [*overrides, "unimodal.tactile.folds_at_once=false"]
        ),
        tmp_path / "run_apart",
    )
    (other,) = apart.glob("*.json")
    assert other.name == info.name
    again = json.loads(other.read_text())["selected"]
    assert {k: again[k] for k in ("epochs", "best_epoch", "epochs_run")} == {
        k: selected[k] for k in ("epochs", "best_epoch", "epochs_run")
    }
    assert again["temperature"] == pytest.approx(selected["temperature"], rel=1e-4)
    # refit_length=steps: the same selection (the same seed: the same folds and fold nets),
    # another net in the store, its refit as many steps as a fold's: 2/3 of the epochs,
    # since 3 folds partition the rows
    steps = tmp_path / "steps"
    run(
        train_config(
            tiny_cache_cfg,
            steps,
            "tactile",
            [*overrides, "unimodal.tactile.selection.refit_length=steps"],
        ),
        tmp_path / "run_steps",
    )
    (by_steps,) = steps.glob("*.json")
    assert by_steps.name != info.name
    chosen = json.loads(by_steps.read_text())["selected"]
    assert chosen["best_epoch"] == selected["best_epoch"] and chosen["epochs"] == epochs
    assert chosen["temperature"] == pytest.approx(selected["temperature"], rel=1e-4)
    assert chosen["refit_epochs"] == max(1, int(np.rint(epochs * 2 / 3)))
    (curve,) = [c for n, c in net_curves(steps / LOGS).items() if n.endswith("_refit")]
    assert len(curve["train/loss"]) == chosen["refit_epochs"]
    with pytest.raises(StrategyError, match=r"selection.refit=true"):
        run(
            train_config(
                tiny_cache_cfg,
                store,
                "tactile",
                [
                    "unimodal=selected",
                    "unimodal.tactile.selection.folds=3",
                    "unimodal.tactile.selection.refit=false",
                ],
            ),
            tmp_path / "r",
        )


def _copy_with_new_times(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, copy_function=shutil.copy)  # contents only, new mtimes
    for p in dst.rglob("*"):
        os.utime(p, ns=(1_500_000_000_000_000_000, 1_500_000_000_000_000_000))
    return dst


@pytest.mark.slow
def test_a_copy_of_the_dataset_elsewhere_gives_the_same_keys_and_metrics(tiny_dataset, tmp_path):
    from fillsense.utils.compose import data_config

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
    from fillsense.reporting.calibration import calibration_md, calibration_summary
    from fillsense.reporting.figures import reliability_plots

    def metrics(recipe, seed, strategy="tactile", ece_=0.1):
        return {
            "run_dir": str(tmp_path / recipe / strategy / str(seed)),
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
    for m in runs[2:4]:  # the selected recipe's runs wrote each sample's confidence
        d = Path(m["run_dir"])
        d.mkdir(parents=True)
        rows = [f"{i},lift{i // 5},{i},a,{'a' if i % 3 else 'b'},0.7" for i in range(10)]
        (d / "predictions.csv").write_text(
            "index,recording,stamp_ns,label,pred,confidence\n" + "\n".join(rows) + "\n"
        )
    summary = calibration_summary(runs)
    assert summary[0]["lift_wise"] is None and summary[0]["lift_interval"] is None
    lo, hi = summary[1]["lift_interval"]
    assert summary[1]["lift_wise"].expected > 0 and 0 <= lo <= hi
    assert [(c["strategy"], c["variant"]) for c in summary] == [
        ("tactile", "unimodal.name=paper"),
        ("tactile", "unimodal.name=selected"),
    ]
    # each run's ECE is its bins' (|1 - 0.8| + |3 - 2.4| over 5 samples), not metrics.json's
    assert summary[0]["ece"] == pytest.approx(0.16)
    assert summary[0]["bins"]["count"].tolist() == [0, 4, 6]
    # the pooled bins: |2 - 1.6| + |6 - 4.8| over 10 samples
    assert summary[0]["pooled_ece"] == pytest.approx(0.16)
    assert summary[0]["n_samples"] == 10
    assert 0 < summary[0]["calibrated"].expected < summary[0]["calibrated"].high
    md = "\n".join(calibration_md(summary))
    assert "unimodal.name=selected" in md and "0.160" in md and "hard_vote" not in md
    written = reliability_plots(tmp_path, summary)
    assert len(written) == 2 and all((tmp_path / w).stat().st_size > 5000 for w in written)


SELECTED_MID_FUSION = [
    "unimodal=selected",
    "data.split.method=sample",
    "modalities=[tactile,proprio]",
    "stacking.folds=2",
    "strategy.epochs=2",
    "unimodal.tactile.epochs=6",
    "unimodal.proprio.epochs=6",
    "unimodal.tactile.selection.capacity=[{net:{hidden:[]},optimizer:{lr:0.01}},"
    "{net:{hidden:[12]}}]",
    "unimodal.proprio.selection.capacity=[{net:{hidden:[]},optimizer:{lr:0.01}},"
    "{net:{hidden:[12]}}]",
]


@pytest.mark.slow
def test_stacking_fold_nets_train_as_the_whole_split_net_was_selected(tiny_cache_cfg, tmp_path):
    """Where cross-fit mid fusion is evaluated through its fold nets (``fold_mean``), the fold
    nets are not selected again on their own folds: they train for the epochs the net of the
    whole training split kept, with its temperature."""
    import json

    store = tmp_path / "store"
    cfg = train_config(
        tiny_cache_cfg,
        store,
        "mid_fusion",
        [*SELECTED_MID_FUSION, "stacking.evaluate_with=fold_mean"],
    )
    run(cfg, tmp_path / "run")
    infos = {p.stem: json.loads(p.read_text()) for p in store.glob("*.json")}
    wholes = {k: i for k, i in infos.items() if i["fold"] is None}
    folds = {k: i for k, i in infos.items() if i["fold"] is not None}
    assert sorted(i["modality"] for i in wholes.values()) == ["proprio", "tactile"]
    assert len(folds) == 4
    curves = net_curves(store / LOGS)
    for key, info in folds.items():
        whole = info["as_selected_for"]["net"]
        chosen = wholes[whole]["selected"]
        assert info["as_selected_for"]["epochs"] == chosen["epochs"] == chosen["refit_epochs"]
        # the capacity the whole split's selection chose
        assert info["as_selected_for"]["architecture"] == chosen["net"]
        assert info["as_selected_for"]["optimizer"] == chosen.get("optimizer", {})
        assert ("optimizer" in chosen) == (chosen["net"]["hidden"] == [])
        fold_state = torch.load(store / f"{key}.pt", weights_only=True)
        whole_state = torch.load(store / f"{whole}.pt", weights_only=True)
        assert {k: v.shape for k, v in fold_state.items()} == {
            k: v.shape for k, v in whole_state.items()
        }
        t_whole = torch.load(store / f"{whole}.pt", weights_only=True)["temperature"]
        assert torch.load(store / f"{key}.pt", weights_only=True)["temperature"] == t_whole
        (name,) = [n for n in curves if n.endswith(key[:8])]
        assert len(curves[name]["train/loss"]) == chosen["epochs"]
        assert not any(t.startswith("inner/") for t in curves[name])


@pytest.mark.slow
def test_cross_fit_stacks_the_selections_own_out_of_fold_probabilities(
    tiny_cache_cfg, tmp_path, monkeypatch
):
    """Under a selecting recipe, cross-fit mid fusion trains no fold net: its features are the
    selection's folds' probabilities at the kept epoch count, with the kept temperature, each
    row's from the fold that held it out (stored with the net, so a later run reads them)."""
    import fillsense.strategies.stacking as stacking
    import fillsense.strategies.unimodal_training as unimodal

    folds, features = {}, []
    real_folds = unimodal.UnimodalTraining._fit_folds

    def spy_folds(self, new_net, candidates, name, splits, k):
        fitted = real_folds(self, new_net, candidates, name, splits, k)
        for (_, (fit_rows, inner)), (fits, _) in zip(splits, fitted, strict=True):
            folds.setdefault(self.sense, []).append((fit_rows, inner, fits))
        return fitted

    real_set = stacking.FeatureSet.__init__

    def spy_set(self, feats, labels):
        features.append(feats.clone())
        real_set(self, feats, labels)

    monkeypatch.setattr(unimodal.UnimodalTraining, "_fit_folds", spy_folds)
    monkeypatch.setattr(stacking.FeatureSet, "__init__", spy_set)
    store = tmp_path / "store"
    cfg = train_config(tiny_cache_cfg, store, "mid_fusion", SELECTED_MID_FUSION)
    run(cfg, tmp_path / "run")
    infos = {p.stem: json.loads(p.read_text()) for p in store.glob("*.json")}
    assert all(i["fold"] is None for i in infos.values())  # no fold net trained
    train = np.asarray(json.loads((tmp_path / "run" / "split.json").read_text())["train"])
    position = {int(r): i for i, r in enumerate(train)}
    (feats,) = features
    n = feats.shape[1] // 2  # two senses
    for j, sense in enumerate(["proprio", "tactile"]):  # the fusion's senses, sorted
        (key,) = [k for k, i in infos.items() if i["modality"] == sense]
        chosen = infos[key]["selected"]
        oof = torch.load(store / f"{key}.oof.pt", weights_only=True)
        rows = oof["rows"].numpy()
        # every training row once, each from the fold that held it out and never trained on it
        assert sorted(rows.tolist()) == sorted(train.tolist())
        assert len(folds[sense]) == chosen["folds"] == 3
        assert rows.tolist() == np.concatenate([inner for _, inner, _ in folds[sense]]).tolist()
        assert all(not set(fit) & set(inner) for fit, inner, _ in folds[sense])
        # the chosen capacity's logits at the kept epoch count, over the kept temperature
        # (the same computation as the selection's, run again: equal to float rounding)
        epochs, t = chosen["epochs"], chosen["temperature"]
        logits = torch.cat(
            [
                fits[chosen["capacity"]].logits[
                    min(epochs, len(fits[chosen["capacity"]].logits)) - 1
                ]
                for _, _, fits in folds[sense]
            ]
        )
        torch.testing.assert_close(oof["probs"], (logits / t).softmax(-1), rtol=0, atol=1e-6)
        at = torch.as_tensor([position[int(r)] for r in rows])
        # the features are the stored probabilities, placed by row: a copy, no arithmetic,
        # so the tolerance only keeps the test off float identity (rows differ by far more)
        torch.testing.assert_close(feats[at, j * n : (j + 1) * n], oof["probs"], rtol=0, atol=1e-7)
    # a second run of another seed-sharing strategy reads them from the store: nothing trains
    features.clear()
    again = train_config(
        tiny_cache_cfg, store, "mid_fusion", [*SELECTED_MID_FUSION, "strategy.epochs=1"]
    )
    run(again, tmp_path / "again")
    torch.testing.assert_close(features[0], feats, rtol=0, atol=1e-7)
    assert len(list(store.glob("*.json"))) == 2


@pytest.mark.slow
def test_selection_chooses_the_capacity_and_the_run_rebuilds_it(tiny_cache_cfg, tmp_path):
    """Among the recipe's capacities (neither of them the recipe's own ``net``), the one of
    best mean inner loss over the folds is kept, stored with the net and with the run; the run
    loads back as that net (predict, robustness)."""
    from fillsense.apps.robustness import evaluate_run
    from fillsense.rundir.load import load_run

    store = tmp_path / "store"
    capacity = [{"hidden": []}, {"hidden": [7]}]  # the linear one with its own lr
    cfg = train_config(
        tiny_cache_cfg,
        store,
        "proprio",
        [
            "unimodal=selected",
            "data.split.method=sample",
            "unimodal.proprio.epochs=4",
            "unimodal.proprio.selection.folds=2",
            "unimodal.proprio.selection.capacity=[{net:{hidden:[]},optimizer:{lr:0.01}},"
            "{net:{hidden:[7]}}]",
        ],
    )
    metrics = run(cfg, tmp_path / "run")
    (info,) = [json.loads(p.read_text()) for p in store.glob("*.json")]
    selected = info["selected"]
    scores = selected["capacity_scores"]
    assert len(scores) == 2 and selected["capacity"] == int(np.argmin(scores))
    chosen = {**dict(cfg.unimodal.proprio.net), **capacity[selected["capacity"]]}
    assert selected["net"] == chosen
    curves = net_curves(store / LOGS)
    for c in range(2):  # each capacity on each fold, under its own name
        for f in range(2):
            assert any(n.endswith(f"_c{c}_cv{f}of2") for n in curves), sorted(curves)
    model = json.loads((tmp_path / "run" / "model.json").read_text())
    assert model["unimodal_nets"] == {"proprio": chosen}
    trained = load_run(tmp_path / "run")
    linears = [m for m in trained.module.modules() if isinstance(m, torch.nn.Linear)]
    assert len(linears) == len(chosen["hidden"]) + 1
    zero = [r for r in evaluate_run(trained, ["proprio"]) if r["level"] == 0.0]
    assert zero[0]["accuracy"] == pytest.approx(metrics["accuracy"], abs=1e-6)


@pytest.mark.slow
def test_the_default_recipe_falls_back_on_one_lift_per_class(tiny_cache_cfg, tmp_path, caplog):
    """The tiny data holds out one of each class's 2 lifts: one training lift per class
    leaves nothing to select on. The default recipe trains the paper recipe's fixed epochs,
    temperature 1, and says so."""
    import logging

    store = tmp_path / "store"
    cfg = train_config(tiny_cache_cfg, store, "tactile", ["unimodal=selected"])
    with caplog.at_level(logging.WARNING, logger="fillsense.strategies.unimodal_training"):
        metrics = run(cfg, tmp_path / "run")
    warned = [r.getMessage() for r in caplog.records if "none to hold out" in r.getMessage()]
    assert warned and "unimodal.tactile.selection" in warned[0], caplog.text
    assert "1 training recording" in warned[0] and "unimodal.fallback" in warned[0]
    (info,) = [json.loads(p.read_text()) for p in store.glob("*.json")]
    paper = compose_config("train", ["unimodal=paper"]).unimodal.tactile
    assert info["selected"]["fallback"] == "paper"
    assert info["selected"]["epochs"] == paper.epochs
    assert info["selected"]["net"] == dict(paper.net) | {"hidden": list(paper.net.hidden)}
    assert torch.load(next(store.glob("*.pt")), weights_only=True)["temperature"] == 1.0
    (name,) = [d.name for d in (store / LOGS).iterdir()]
    assert len(net_curves(store / LOGS)[name]["train/loss"]) == paper.epochs
    assert len(net_curves(store / LOGS)[name]["val/accuracy"]) == paper.epochs
    assert metrics["recipe"] == "selected"


def test_selection_uses_as_many_folds_as_every_class_can_fill(known_answer, caplog):
    import logging

    from fillsense.strategies.unimodal_training import selection_plan

    dm = build_datamodule({**known_answer["data"], "seed": 0}, load=["tactile"])
    dm.setup("fit")
    ucfg = compose_config("train", []).unimodal.tactile
    rows = dm.train_rows
    assert selection_plan(dm, ucfg, rows, "unimodal.tactile.selection") == {"folds": 3}
    first = dm.labels[rows][0]
    lifts = np.unique(dm.recordings[rows][dm.labels[rows] == first])
    two = rows[~np.isin(dm.recordings[rows], lifts[2:])]  # 2 training lifts of that class
    with caplog.at_level(logging.WARNING, logger="fillsense.strategies.unimodal_training"):
        assert selection_plan(dm, ucfg, two, "unimodal.tactile.selection") == {"folds": 2}
    assert f"{dm.class_names[first]} has 2 training recordings, fewer than folds=3" in caplog.text
    one = rows[~np.isin(dm.recordings[rows], lifts[1:])]
    assert selection_plan(dm, ucfg, one, "x") == {"fallback": "paper"}

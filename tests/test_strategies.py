"""The seven strategies, the metrics they write, the model store, the train app."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hydra.utils import get_class
from omegaconf import OmegaConf

from conftest import event_writers, net_curves, run_cli, train_config
from fillsense.apps.train import run
from fillsense.rundir.scan import strategy_order
from fillsense.strategies.config import strategy_of
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.voting import UNDECIDED, hard_vote, soft_vote
from fillsense.utils.paths import CONF_DIR


def _listed(fuses: bool) -> list[str]:
    """The strategies the experiments sweep (conf/train.yaml), the fusions or the others."""
    conf = Path(CONF_DIR) / "strategy"
    return [
        s
        for s in strategy_order()
        if get_class(OmegaConf.load(conf / f"{s}.yaml")._target_).fuses == fuses
    ]


FUSIONS, UNIMODAL = _listed(fuses=True), _listed(fuses=False)
SUBSETS = [
    ["vision", "tactile"],
    ["vision", "proprio"],
    ["tactile", "proprio"],
    ["vision", "tactile", "proprio"],
]


def test_hard_vote_majority_and_ties():
    preds = torch.tensor(
        [
            [0, 1, 2, 3, 4],  # vision
            [0, 1, 0, 3, 5],  # tactile
            [1, 2, 2, 6, 6],
        ]
    )  # proprio
    assert hard_vote(preds, 7).tolist() == [0, 1, 2, 3, UNDECIDED]
    two = torch.tensor([[0, 1], [0, 2]])  # two senses: agree, or a tie
    assert hard_vote(two, 3).tolist() == [0, UNDECIDED]


def test_soft_vote_sums_probabilities():
    probs = torch.tensor([[[0.6, 0.4, 0.0]], [[0.0, 0.45, 0.55]], [[0.1, 0.5, 0.4]]])
    # argmaxes are 0, 2, 1 (a hard-vote tie); the sums are 0.7, 1.35, 0.95
    assert soft_vote(probs).tolist() == [1]


def _check_files(run_dir: Path, strategy: str, modalities: list[str]) -> dict:
    """A finished run's files agree with each other and with what its kind says it does."""
    kind = strategy_of(OmegaConf.load(run_dir / "config.yaml").strategy)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    with open(run_dir / "predictions.csv") as f:
        rows = list(csv.DictReader(f))
    names = metrics["class_names"]
    assert metrics["strategy"] == strategy and metrics["modalities"] == sorted(modalities)
    assert metrics["n_val"] == len(rows) > 0
    correct = [r["pred"] == r["label"] for r in rows]
    assert metrics["accuracy"] == pytest.approx(np.mean(correct), abs=1e-6)
    cm = np.zeros((len(names), len(names)), int)
    for r in rows:
        if r["pred"] != "undecided":
            cm[names.index(r["label"]), names.index(r["pred"])] += 1
    assert cm.tolist() == metrics["confusion_matrix"]
    for c in names:
        mine = [r["pred"] == c for r in rows if r["label"] == c]
        assert metrics["per_class_accuracy"][c] == pytest.approx(np.mean(mine), abs=1e-6)
    if kind.fuses and kind.unimodal_nets(modalities):  # each fused net's probabilities
        for m in modalities:
            p = np.array([[float(r[f"p_{m}_{c}"]) for c in names] for r in rows])
            assert np.allclose(p.sum(1), 1, atol=1e-4)
    # the strategy's own probabilities, whose argmax is its prediction (a hard vote's vote
    # shares are not probabilities: none written)
    if kind.scores_are_probabilities:
        own = np.array([[float(r[f"prob_{c}"]) for c in names] for r in rows])
        assert np.allclose(own.sum(1), 1, atol=1e-4)
        assert [names[i] for i in own.argmax(1)] == [r["pred"] for r in rows]
        assert np.allclose(own.max(1), [float(r["confidence"]) for r in rows], atol=2e-6)
    else:
        assert not any(k.startswith("prob_") for k in rows[0])
    if kind.can_abstain:
        undecided = np.mean([r["pred"] == "undecided" for r in rows])
        assert metrics["undecided_rate"] == pytest.approx(undecided)
    else:
        assert metrics["undecided_rate"] is None
    split = json.loads((run_dir / "split.json").read_text())
    assert sorted(int(r["index"]) for r in rows) == sorted(split["val"])
    assert list(run_dir.glob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"images": 0})
    events.Reload()
    # every epoch's accuracy, then the final validation's, the one with a confusion figure
    # (drawn once: a figure costs as much as an epoch)
    assert len(events.Scalars("val/accuracy")) == (kind.epochs + 1 if kind.trains else 1)
    assert len(events.Images("val/confusion_matrix")) == 1
    # the run's hparams and their metrics are on disk when run returns (its writer closed)
    assert events.Scalars("hp/accuracy")[0].value == pytest.approx(metrics["accuracy"])
    # the accuracy per lift: the report's figure from predictions.csv (one verdict rule),
    # every epoch and in the hparams
    from fillsense.reporting.lifts import anytime_accuracy, lift_rule

    assert metrics["lifts_held_out"]  # the tiny runs hold out whole recordings
    anytime = anytime_accuracy(rows, sequential=metrics["sequential"])
    assert metrics["lift_rule"] == lift_rule(anytime)
    assert metrics["lift_accuracy"] == pytest.approx(anytime[lift_rule(anytime)][None])
    if kind.scores_are_probabilities:
        assert metrics["lift_accuracy_log_prob"] == pytest.approx(anytime["log_prob"][None])
    assert metrics["n_lifts"] == len({r["recording"] for r in rows})
    lifts = events.Scalars("val/lift_accuracy")
    assert len(lifts) == len(events.Scalars("val/accuracy"))
    assert lifts[-1].value == pytest.approx(metrics["lift_accuracy"])
    assert events.Scalars("hp/lift_accuracy")[0].value == pytest.approx(metrics["lift_accuracy"])
    hparams = yaml.safe_load((run_dir / "hparams.yaml").read_text())
    assert hparams["strategy"] == strategy and hparams["seed"] == metrics["seed"]
    state = torch.load(run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert state
    if kind.trains:
        ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=True)
        assert ckpt["state_dict"].keys() == state.keys()
    return metrics


@pytest.mark.slow
@pytest.mark.parametrize("strategy", UNIMODAL)
def test_unimodal_strategies_end_to_end(tiny_cache_cfg, tmp_path, strategy):
    cfg = train_config(tiny_cache_cfg, tmp_path / "store", strategy)
    before = event_writers()
    run(cfg, tmp_path / "run")
    # every TensorBoard writer of the run (its own, its nets') closed: a sweep's worker
    # process runs job after job, and an open writer is a thread, a file and unwritten events
    assert event_writers() <= before
    _check_files(tmp_path / "run", strategy, [strategy])


@pytest.mark.slow
@pytest.mark.parametrize("strategy", FUSIONS)
@pytest.mark.parametrize("subset", SUBSETS, ids=["+".join(s) for s in SUBSETS])
def test_every_fusion_over_every_subset(tiny_cache_cfg, tmp_path_factory, strategy, subset):
    store = tmp_path_factory.getbasetemp() / "shared_store"  # reuse across the grid
    cfg = train_config(tiny_cache_cfg, store, strategy, [f"modalities=[{','.join(subset)}]"])
    run_dir = tmp_path_factory.mktemp("run")
    run(cfg, run_dir)
    _check_files(run_dir, strategy, subset)


@pytest.mark.slow
def test_the_second_strategy_of_a_seed_trains_no_unimodal_net(tiny_cache_cfg, tmp_path):
    store = tmp_path / "store"
    run(train_config(tiny_cache_cfg, store, "soft_vote"), tmp_path / "a")
    trained = sorted(p.name for p in store.glob("*.pt"))
    assert len(trained) == 3
    run(train_config(tiny_cache_cfg, store, "hard_vote"), tmp_path / "b")
    run(train_config(tiny_cache_cfg, store, "tactile"), tmp_path / "c")
    assert sorted(p.name for p in store.glob("*.pt")) == trained
    # another seed is another model
    run(train_config(tiny_cache_cfg, store, "tactile", ["seed=1"]), tmp_path / "d")
    assert len(list(store.glob("*.pt"))) == 4


@pytest.mark.slow
def test_same_config_twice_gives_identical_metrics(tiny_cache_cfg, tmp_path):
    for d in ("a", "b"):
        run(
            train_config(
                tiny_cache_cfg,
                tmp_path / f"store_{d}",
                "sensor_fusion",
                ["modalities=[tactile,proprio]"],
            ),
            tmp_path / d,
        )
    a, b = ((tmp_path / d / "metrics.json").read_text() for d in ("a", "b"))
    assert a == b


@pytest.mark.slow
def test_a_fusion_on_nets_it_trained_equals_one_on_the_same_nets_stored(tiny_cache_cfg, tmp_path):
    """A run that trains its unimodal nets goes on with them as the store gives them back, so
    the same config on a store that already holds them is the same computation after it."""
    store = tmp_path / "store"
    cfg = train_config(tiny_cache_cfg, store, "mid_fusion", ["modalities=[tactile,vision]"])
    for d in ("cold", "warm"):
        run(cfg, tmp_path / d)
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("cold", "warm"))
    assert a["accuracy"] == b["accuracy"] and a["confusion_matrix"] == b["confusion_matrix"]
    preds = [(tmp_path / d / "predictions.csv").read_text() for d in ("cold", "warm")]
    assert preds[0] == preds[1]


@pytest.mark.slow
def test_learning_curves_logged_or_not_leave_the_weights_the_same(tiny_cache_cfg, tmp_path):
    """The nets' validation curves read the run's validation split every epoch. A run with
    TensorBoard trains the same nets and the same fusion as one without: nothing is chosen on
    a curve, and its passes draw from no random stream that training draws from (the
    fusion's sense dropout draws from torch's global one)."""
    from omegaconf import open_dict

    from fillsense.strategies.store import LOGS

    weights = {}
    for d, logged in (("logged", True), ("quiet", False)):
        cfg = train_config(
            tiny_cache_cfg,
            tmp_path / f"store_{d}",
            "mid_fusion",
            ["modalities=[tactile,proprio]", "strategy.sense_dropout=0.3"],
        )
        if not logged:
            with open_dict(cfg):
                cfg.logger = None
        run(cfg, tmp_path / d)
        stored = sorted((tmp_path / f"store_{d}").glob("*.pt"))
        weights[d] = {p.name: torch.load(p, weights_only=True) for p in stored}
        weights[d]["fusion"] = torch.load(
            tmp_path / d / "checkpoints" / "final.pt", weights_only=True
        )
    # the whole split's nets with their validation curves, the stacking's fold nets without
    curves = net_curves(tmp_path / "store_logged" / LOGS)
    folds = [c for c in curves if "_fold" in c]
    assert len(folds) == 4 and len(curves) == 6, curves
    for name, tags in curves.items():
        epochs = len(tags["train/loss"])
        assert len(tags.get("val/accuracy", [])) == (0 if name in folds else epochs), name
    assert not (tmp_path / "store_quiet" / LOGS).exists()
    assert weights["logged"].keys() == weights["quiet"].keys()
    # exact: the same computation run twice in one process, logging the only difference
    for name, state in weights["logged"].items():
        for k, v in state.items():
            assert torch.equal(v, weights["quiet"][name][k]), (name, k)


@pytest.mark.slow
def test_cross_fit_never_feeds_a_samples_own_prediction(tiny_cache_cfg, tmp_path, monkeypatch):
    import fillsense.strategies.stacking as stacking
    import fillsense.strategies.unimodal_training as unimodal

    seen = []
    real = unimodal.UnimodalTraining.net

    def spy(self, rows, fold=None):
        seen.append((fold, set(rows.tolist())))
        return real(self, rows, fold)

    predicted = []
    real_predict = stacking.predict_probs

    def spy_predict(net, modality, dm, rows):
        predicted.append(set(rows.tolist()))
        return real_predict(net, modality, dm, rows)

    monkeypatch.setattr(unimodal.UnimodalTraining, "net", spy)
    monkeypatch.setattr(stacking, "predict_probs", spy_predict)
    cfg = train_config(
        tiny_cache_cfg,
        tmp_path / "store",
        "mid_fusion",
        ["modalities=[tactile,proprio]", "stacking.folds=3"],
    )
    run(cfg, tmp_path / "run")
    folds = [rows for fold, rows in seen if fold is not None]
    assert len(folds) == 3 * 2
    # each fold net predicts exactly the rows it was not trained on
    for (fold, trained_on), rows in zip(
        [s for s in seen if s[0] is not None], predicted[: len(folds)], strict=True
    ):
        assert not trained_on & rows and fold[1] == 3
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert set().union(*predicted[: len(folds)]) == set(split["train"])


def test_wrong_input_says_what_to_do(tiny_cache_cfg, tmp_path):
    with pytest.raises(StrategyError, match=r"fuses at least two modalities.*strategy=tactile"):
        run(
            train_config(tiny_cache_cfg, tmp_path, "soft_vote", ["modalities=[tactile]"]),
            tmp_path / "r",
        )
    with pytest.raises(StrategyError, match=r"\['smell'\] are not in the data"):
        run(
            train_config(tiny_cache_cfg, tmp_path, "mid_fusion", ["modalities=[tactile,smell]"]),
            tmp_path / "r",
        )
    with pytest.raises(
        StrategyError,
        match=r"no trained proprio net for seed 0.*strategy=unimodal modalities=\[proprio\]",
    ):
        run(
            train_config(tiny_cache_cfg, tmp_path / "empty", "hard_vote", ["reuse_only=true"]),
            tmp_path / "r",
        )
    for strategy, bad, key in (
        ("mid_fusion", "strategy.batches_per_read=0", "strategy.batches_per_read"),
        ("soft_vote", "unimodal.tactile.batch_size=-1", "unimodal.tactile.batch_size"),
    ):
        with pytest.raises(StrategyError, match=rf"{key} must be a positive integer"):
            run(train_config(tiny_cache_cfg, tmp_path, strategy, [bad]), tmp_path / "r")
    for strategy in ("sensor_fusion", "temporal"):
        with pytest.raises(StrategyError, match=r"strategy.net.dense_arms must be one of"):
            cfg = train_config(
                tiny_cache_cfg,
                tmp_path,
                strategy,
                ["strategy.net.dense_arms=both", "data.split.method=recording"],
            )
            run(cfg, tmp_path / "r")
    proc = run_cli("fillsense.train", "strategy=majority", f"hydra.run.dir={tmp_path / 'x'}")
    assert proc.returncode != 0 and "strategy/majority" in proc.stderr
    assert "soft_vote" in proc.stderr


def _bare_trainer(**kwargs):
    """A CPU Trainer that writes nothing: no logger, checkpoint, progress bar or summary."""
    import lightning as L

    return L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        **kwargs,
    )


def test_batches_per_read_gives_the_same_updates_as_one_batch_per_step():
    """Reading 4 batches at once and stepping through them is the same training as one
    batch per Lightning step: the same weights after two epochs (the last read is short)."""
    import functools

    import lightning as L
    from torch.utils.data import BatchSampler, DataLoader

    from fillsense.data import identity_collate
    from fillsense.data.datamodule import EpochShuffle
    from fillsense.nets import build_mlp
    from fillsense.strategies.inference import MidFusionInference
    from fillsense.strategies.modules import MidFusionModule
    from fillsense.strategies.stacking import FeatureSet

    g = torch.Generator().manual_seed(0)
    ds = FeatureSet(torch.rand(203, 6, generator=g), torch.randint(0, 3, (203,), generator=g))

    def trained(per_read: int) -> dict[str, torch.Tensor]:
        L.seed_everything(0, verbose=False)
        module = MidFusionModule(
            MidFusionInference({}, build_mlp(in_dim=6, num_classes=3, hidden=[8]), 3),
            optimizer=functools.partial(torch.optim.Adam, lr=0.01, fused=True),
            step_rows=5,
        )
        loader = DataLoader(
            ds,
            batch_sampler=BatchSampler(EpochShuffle(len(ds), 3), 5 * per_read, drop_last=False),
            collate_fn=identity_collate,
        )
        trainer = _bare_trainer(max_epochs=2)
        trainer.fit(module, train_dataloaders=loader)
        assert trainer.global_step == 2 * 41  # optimizer steps, whatever the reads
        return {k: v.clone() for k, v in module.model.fusion.state_dict().items()}

    one, four = trained(1), trained(4)
    # Not bit for bit: a batch stepped as a view into a larger read may take other SIMD paths
    # in the matmul and the loss's reductions than the same rows as a batch of their own (on
    # an AMD EPYC 16 of 48 weights differed by up to 7.5e-8). Each gradient then differs by a
    # few float32 roundings (relative ~1e-6), and Adam moves a weight by at most about lr a
    # step, so 82 steps drift by at most 82 x lr x 1e-6 ~ 1e-6. A step skipped, repeated or
    # taken on other rows moves weights by ~lr (1e-2): 1e-5 tells the two apart.
    for k in one:
        torch.testing.assert_close(four[k], one[k], rtol=0, atol=1e-5)


def test_mid_fusion_runs_its_frozen_nets_over_the_validation_rows_once():
    """Each validation epoch of mid fusion evaluates the fusion net on the unimodal nets'
    probabilities of the first epoch: the frozen nets run once per validation batch, and
    every epoch's evaluation is the one a fresh pass gives (the same computation)."""
    import functools

    import lightning as L
    from torch.utils.data import BatchSampler, DataLoader, SequentialSampler

    from fillsense.data import identity_collate
    from fillsense.nets import build_mlp
    from fillsense.strategies.inference import MidFusionInference
    from fillsense.strategies.modules import MidFusionModule
    from fillsense.strategies.stacking import FeatureSet

    g = torch.Generator().manual_seed(0)
    n, senses = 40, {"a": 4, "b": 6}
    raw = [
        {"a": torch.rand(4, generator=g), "b": torch.rand(6, generator=g), "label": i % 3}
        for i in range(n)
    ]

    class Rows(torch.utils.data.Dataset):
        def __len__(self):
            return n

        def __getitems__(self, idx):
            return {
                "a": torch.stack([raw[i]["a"] for i in idx]),
                "b": torch.stack([raw[i]["b"] for i in idx]),
                "label": torch.tensor([raw[i]["label"] for i in idx]),
                "index": torch.tensor(idx),
            }

    L.seed_everything(0, verbose=False)
    nets = {m: build_mlp(in_dim=d, num_classes=3, hidden=[5]) for m, d in senses.items()}
    calls = {m: 0 for m in nets}
    for m, net in nets.items():
        net.register_forward_hook(lambda *_, m=m: calls.__setitem__(m, calls[m] + 1))
    model = MidFusionInference(nets, build_mlp(in_dim=6, num_classes=3, hidden=[8]), 3)
    evaluations = []

    class Record(L.Callback):
        def on_validation_batch_end(self, trainer, module, outputs, batch, batch_idx, *_):
            with torch.no_grad():
                evaluations.append((outputs.evaluation, module.model.evaluate(batch)))

    module = MidFusionModule(
        model, optimizer=functools.partial(torch.optim.Adam, lr=0.01), step_rows=8
    )
    features = FeatureSet(torch.rand(n, 6, generator=g), torch.randint(0, 3, (n,), generator=g))
    train = DataLoader(
        features,
        batch_sampler=BatchSampler(SequentialSampler(features), 8, drop_last=False),
        collate_fn=identity_collate,
    )
    val = DataLoader(
        Rows(),
        batch_sampler=BatchSampler(SequentialSampler(range(n)), 16, drop_last=False),
        collate_fn=identity_collate,
    )
    trainer = _bare_trainer(max_epochs=3, num_sanity_val_steps=0, callbacks=[Record()])
    trainer.fit(module, train_dataloaders=train, val_dataloaders=val)
    # 3 validation batches a pass; the hooks also count each fresh pass of the callback
    assert len(evaluations) == 3 * 3
    assert calls == {"a": 3 + 3 * 3, "b": 3 + 3 * 3}
    # The held probabilities were computed in Lightning's validation loop (inference mode),
    # the fresh ones under no_grad, so another CPU may take another kernel path: compared
    # to float32 rounding (atol 1e-6), not bit for bit. Another batch's probabilities (a
    # stale or misplaced entry) differ by up to 0.05 here (0.01 on average).
    for held, fresh in evaluations:
        torch.testing.assert_close(held.scores, fresh.scores, rtol=0, atol=1e-6)
        for m in senses:
            torch.testing.assert_close(held.sense_probs[m], fresh.sense_probs[m], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_fusion_defaults_follow_a_two_sense_dataset(tiny_cache_cfg, tmp_path):
    """Data with touch and joints only: soft_vote (default: every sense of the data) fuses
    those two; an explicit modalities=[...] still names what is missing."""
    two = ["data.modalities=[tactile,proprio]", "data.sync.lead=null"]
    cfg = train_config(tiny_cache_cfg, tmp_path / "store", "soft_vote", two)
    assert list(cfg.strategy.modalities) == ["tactile", "proprio"]
    metrics = run(cfg, tmp_path / "run")
    assert metrics["modalities"] == ["proprio", "tactile"]
    _check_files(tmp_path / "run", "soft_vote", ["proprio", "tactile"])
    with pytest.raises(StrategyError, match=r"\['vision'\] are not in the data"):
        run(
            train_config(
                tiny_cache_cfg,
                tmp_path / "store",
                "soft_vote",
                [*two, "modalities=[vision,tactile]"],
            ),
            tmp_path / "r",
        )


def test_a_new_vote_rule_is_one_class_in_one_place(monkeypatch):
    """A toy rule (the most confident sense decides), registered once: a Vote strategy named
    with it says what the rule says (abstains, probabilities) and votes by it."""
    from omegaconf import OmegaConf

    from fillsense.strategies import voting
    from fillsense.strategies.inference import VoteInference

    class MostConfident(voting.VoteRule):
        name = "most_confident"

        def __call__(self, probs, log_prior):
            best = probs.max(-1).values.argmax(0)  # (N,) the most confident sense
            scores = probs[best, torch.arange(probs.shape[1])]
            return scores.argmax(-1), scores

    monkeypatch.setitem(voting.VOTE_RULES, "most_confident", MostConfident)
    node = OmegaConf.create(
        {"_target_": "fillsense.strategies.kinds.Vote", "name": "toy", "modalities": ["a", "b"]}
        | {"rule": "most_confident"}
    )
    vote = strategy_of(node)
    assert not vote.can_abstain and vote.scores_are_probabilities
    nets = {m: torch.nn.Identity() for m in ("a", "b")}  # logits in
    model = VoteInference(nets, vote.rule)
    out = model.evaluate(
        {"a": torch.tensor([[0.6, 0.3, 0.1]]).log(), "b": torch.tensor([[0.1, 0.8, 0.1]]).log()}
    )
    assert out.pred.tolist() == [1] and torch.allclose(out.scores, torch.tensor([[0.1, 0.8, 0.1]]))

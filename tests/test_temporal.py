"""The temporal strategy (issue #25, part 1): a lift as a sequence. Its net reads each lift
causally (a row's scores depend on its lift's rows up to it, and on nothing else), its
loader serves whole lifts in time order, it refuses the paper's sample split, and on data
whose answer is known it reaches the per-lift Bayes accuracy."""

from __future__ import annotations

import csv
import json
from collections import defaultdict

import numpy as np
import pytest
import torch

import knownanswer
from conftest import known_answer_config, train_config
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.formats.batch_keys import LIFT_KEY, present_key
from fillsense.formats.run_files import FINAL_CHECKPOINT
from fillsense.nets import build_temporal_fusion
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import (
    SensorFusionInference,
    TemporalInference,
    drop_senses,
)
from fillsense.strategies.modules import SensorFusionModule, TemporalModule

# Float sums over other batch shapes (one lift alone vs. three in a padded batch) take other
# kernels' summation orders: float32 rounding, ~1e-7 relative per op over a few dozen ops.
TOL = 1e-5
# The known-answer lifts are long (120 samples) and their evidence simple: fewer epochs
# than the defaults reach the per-lift Bayes accuracy. Validated once, at the end: a
# validation per epoch cost 60 % of the test's time.
QUICK = {
    "temporal": ["strategy.frame_epochs=5", "strategy.epochs=5"],
    "temporal_mid": ["strategy.epochs=25"],
}
ONE_VALIDATION = ["trainer.num_sanity_val_steps=0", "++trainer.check_val_every_n_epoch=1000"]


def _net(hidden: int = 8, layers: int = 1, **frame):
    """A small temporal net over two vector senses (``frame``: more of the frame encoder's
    keywords)."""
    torch.manual_seed(0)
    return build_temporal_fusion(
        dims=SHAPES,
        num_classes=4,
        conv_blocks=None,
        channels=4,
        conv_dense=8,
        arm=[16],
        join=16,
        head=[16],
        hidden=hidden,
        layers=layers,
        **frame,
    ).eval()


SHAPES = {"a": (5,), "b": (3,)}


def _trained_like(net):
    """The net with a correction that is not zero (as after training), so the GRU counts."""
    with torch.no_grad():
        net.correction.weight.normal_()
        net.correction.bias.normal_()
    return net


def test_a_rows_scores_read_only_its_lift_up_to_it():
    net = _trained_like(_net())
    x = {"a": torch.randn(12, 5), "b": torch.randn(12, 3)}
    lift = torch.tensor([4] * 5 + [1] * 4 + [9] * 3)
    with torch.no_grad():
        y = net(x, lift)
        later = {k: v.clone() for k, v in x.items()}
        later["a"][3:5] += 5.0  # the first lift's last two rows, and nothing else
        y2 = net(later, lift)
        # rows 0-2 saw nothing that changed; the other lifts never see the first
        assert torch.allclose(y[:3], y2[:3], atol=TOL) and torch.allclose(y[5:], y2[5:], atol=TOL)
        assert not torch.allclose(y[3:5], y2[3:5], atol=1e-3)
        # a lift alone gives its scores in a batch of three (padding reaches no real step)
        alone = net({k: v[5:9] for k, v in x.items()}, None)
        assert torch.allclose(alone, y[5:9], atol=TOL)


@pytest.mark.parametrize("hidden,layers", [(8, 2), (0, 1)])
def test_a_step_at_a_time_gives_the_whole_lifts_scores(hidden, layers):
    """What a live robot runs (``step``, one sample of each lift per call, the state carried)
    gives each row the scores the whole batch of lifts gives it."""
    net = _net(hidden, layers)
    if hidden:
        net = _trained_like(net)
    x = {"a": torch.randn(8, 5), "b": torch.randn(8, 3)}
    lift = torch.tensor([0] * 4 + [1] * 4)
    with torch.no_grad():
        whole = net(x, lift)
        state, steps = net.initial_state(2), []
        for t in range(4):  # the two lifts side by side: rows t and 4 + t
            scores, state = net.step({k: v[[t, 4 + t]] for k, v in x.items()}, state)
            steps.append(scores)
    got = torch.stack(steps, 1).reshape(8, -1)
    assert torch.allclose(got, whole, atol=TOL)


def test_an_untrained_correction_leaves_the_accumulated_evidence():
    net = _net()
    x = {"a": torch.randn(6, 5), "b": torch.randn(6, 3)}
    with torch.no_grad():
        y = net(x, torch.tensor([0, 0, 0, 0, 2, 2]))
        ev = net.frame(x).log_softmax(-1)
    steps = torch.arange(1, 5, dtype=torch.float32)[:, None]
    assert torch.allclose(y[:4], ev[:4].cumsum(0) / steps, atol=TOL)
    assert torch.allclose(y[4:], ev[4:].cumsum(0) / steps[:2], atol=TOL)


def test_without_a_gru_the_scores_are_the_accumulated_evidence_alone():
    net = _net(hidden=0, layers=1)
    assert net.gru is None and net.correction is None
    x = {"a": torch.randn(5, 5), "b": torch.randn(5, 3)}
    with torch.no_grad():
        y, own = net.outputs(x, None)
    steps = torch.arange(1, 6, dtype=torch.float32)[:, None]
    assert torch.allclose(y, own.log_softmax(-1).cumsum(0) / steps, atol=TOL)


def test_the_report_takes_a_sequential_runs_verdict_at_the_last_sample_seen():
    from fillsense.reporting.lifts import anytime_accuracy

    def row(rec, t_s, pred, label="full"):
        return {"recording": rec, "stamp_ns": str(int(t_s * 1e9)), "pred": pred, "label": label}

    # a: wrong until 2.5 s (its majority stays wrong); b: right until 1.2 s
    rows = [row("a", 0.0, "empty"), row("a", 1.5, "empty"), row("a", 2.5, "full")]
    rows += [row("b", 0.0, "full"), row("b", 0.3, "full"), row("b", 1.2, "empty")]
    horizons = (0.5, 1.0, 2.0, None)
    frames = anytime_accuracy(rows, horizons)
    seq = anytime_accuracy(rows, horizons, sequential=True)
    assert "own" not in frames and set(seq) == {"majority", "own"}
    assert seq["majority"] == frames["majority"] == {0.5: 0.5, 1.0: 0.5, 2.0: 0.5, None: 0.5}
    assert seq["own"] == {0.5: 0.5, 1.0: 0.5, 2.0: 0.0, None: 0.5}


def test_a_lift_split_in_a_batch_is_an_error():
    x = {"a": torch.randn(4, 5), "b": torch.randn(4, 3)}
    with pytest.raises(ValueError, match="not contiguous"):
        _net()(x, torch.tensor([1, 2, 1, 2]))


def test_sense_dropout_drops_a_sense_for_a_whole_lift():
    lift = torch.repeat_interleave(torch.arange(200), 5)
    batch = {"a": torch.randn(1000, 5), "b": torch.randn(1000, 3), LIFT_KEY: lift}
    out = drop_senses(batch, ["a", "b"], 0.4)
    for m in ("a", "b"):
        per_lift = out[present_key(m)].view(200, 5)
        assert (per_lift == per_lift[:, :1]).all()  # one mask per lift
    kept = torch.stack([out[present_key(m)].view(200, 5)[:, 0] for m in ("a", "b")], 1)
    assert kept.any(1).all() and 0.2 < (~kept).float().mean() < 0.6


def test_the_loader_of_lifts_serves_each_lift_whole_in_time_order(tiny_cache_cfg):
    split = {**tiny_cache_cfg["split"], "method": "recording"}
    dm = build_datamodule({**tiny_cache_cfg, "split": split})
    dm.setup("fit")
    rows = dm.train_rows
    seen = []
    for epoch in (0, 1):
        loader = dm.loader(rows, shuffle=True, batch_size=2, lifts=True)
        loader.batch_sampler.sampler.set_epoch(epoch)
        order = []
        for batch in loader:
            index, lift = batch["index"].numpy(), batch[LIFT_KEY].numpy()
            starts = np.flatnonzero(np.r_[True, lift[1:] != lift[:-1]])
            assert len(starts) <= 2 and len(set(lift)) == len(starts)
            for part in np.split(index, starts[1:]):
                recs = set(dm.recordings[part])
                assert len(recs) == 1  # one lift, whole, in time order
                assert (np.diff(dm.stamps[part]) > 0).all()
                assert len(part) == int((dm.recordings[rows] == recs.pop()).sum())
            order.append(index)
        seen.append(np.concatenate(order))
        assert sorted(seen[-1].tolist()) == sorted(rows.tolist())  # every row once
    assert not np.array_equal(seen[0], seen[1])  # another shuffle of the lifts per epoch


def test_the_shuffled_loader_of_lifts_deals_them_interleaved_by_class(tiny_cache_cfg):
    # split=sample: its training rows hold both lifts of each class (a recording split holds
    # one, and any order would pass); drawn at random, one of each class in the first
    # batch is 2^7 / C(14, 7) = 3.7 % likely per epoch
    split = {**tiny_cache_cfg["split"], "method": "sample"}
    dm = build_datamodule({**tiny_cache_cfg, "split": split})
    dm.setup("fit")
    rows = dm.train_rows
    classes = len(np.unique(dm.labels[rows]))
    assert classes >= 3 and len(dm.lifts(rows)) == 2 * classes
    for epoch in (0, 1):
        loader = dm.loader(rows, shuffle=True, batch_size=classes, lifts=True)
        loader.batch_sampler.sampler.set_epoch(epoch)
        first = next(iter(loader))
        per_lift = [int(first["label"][first[LIFT_KEY] == i][0]) for i in first[LIFT_KEY].unique()]
        # the first round holds one lift of every class (StratifiedShuffle)
        assert sorted(per_lift) == sorted(np.unique(dm.labels[rows]).tolist())


def test_the_frame_epochs_deal_a_frame_strategys_batches_then_whole_lifts(tiny_cache_cfg):
    split = {**tiny_cache_cfg["split"], "method": "recording"}
    dm = build_datamodule({**tiny_cache_cfg, "split": split})
    dm.setup("fit")
    rows = dm.train_rows
    phased = dm.loader(rows, shuffle=True, batch_size=2, lifts=True, frames_first=(2, 5))
    frames = dm.loader(rows, shuffle=True, batch_size=5)  # a frame strategy's training loader
    for epoch in (0, 1, 2, 0):
        phased.batch_sampler.sampler.set_epoch(epoch)  # as Lightning sets it
        frames.batch_sampler.sampler.set_epoch(epoch)
        got = [b["index"].numpy() for b in phased]
        assert sorted(np.concatenate(got).tolist()) == sorted(rows.tolist())  # every row once
        if epoch < 2:  # the frame strategy's batches, in its order
            want = [b["index"].numpy() for b in frames]
            assert len(got) == len(want) and len(phased) == len(want)
            assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
        else:  # then whole lifts, two a batch, as without frame epochs
            lifts = dm.loader(rows, shuffle=True, batch_size=2, lifts=True)
            lifts.batch_sampler.sampler.set_epoch(epoch)
            want = [b["index"].numpy() for b in lifts]
            assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
            assert len(phased) == len(want) < len(frames)


def test_training_batches_of_lifts_hold_one_lift_of_each_class_in_turn():
    from fillsense.data.datamodule import StratifiedShuffle

    strata = np.array([0] * 6 + [1] * 5 + [2] * 6 + [3] * 2)
    order = StratifiedShuffle(strata, seed=3)
    epochs = []
    for epoch in (0, 1, 0):
        order.set_epoch(epoch)
        got = list(order)
        assert sorted(got) == list(range(len(strata)))  # every lift once
        rounds, start = [], 0
        for left in (4, 4, 3, 3, 3, 2):  # the strata with a lift left, round by round
            rounds.append(strata[got[start : start + left]])
            start += left
        assert all(len(set(r)) == len(r) for r in rounds)  # one of each stratum per round
        epochs.append(got)
    assert epochs[0] == epochs[2] and epochs[0] != epochs[1]  # by (seed, epoch) only


QUICK_NETS = ["unimodal=paper", "unimodal.tactile.epochs=3", "unimodal.proprio.epochs=3"]
# The two sequential kinds: over the sensor fusion net, and over mid fusion's.
SEQUENTIAL = ["temporal", "temporal_mid"]


@pytest.mark.parametrize("strategy", SEQUENTIAL)
@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.split.method=sample", "deals the samples of one lift to both training"),
        ("strategy.sense_dropout=1.0", "must be a probability in"),
        ("strategy.net.hidden=-1", "strategy.net.hidden must be an integer >= 0"),
        ("strategy.frame_epochs=-1", "strategy.frame_epochs must be an integer >= 0"),
        ("strategy.frame_batch_size=0", "strategy.frame_batch_size must be an integer >= 1"),
    ],
)
def test_the_temporal_strategy_refuses_what_splits_a_lift(
    tiny_cache_cfg, tmp_path, strategy, override, message
):
    cfg = train_config(tiny_cache_cfg, tmp_path / "s", strategy, [override])
    with pytest.raises(StrategyError, match=message):
        run(cfg, tmp_path / "r")


def test_a_temporal_net_trained_on_frames_alone_gives_the_frame_nets_summed_verdict(
    tiny_cache_cfg, tmp_path
):
    """With every epoch a frame epoch, the temporal strategy's frame encoder is trained as
    the sensor fusion net is (the same initial weights, batches and loss), and its untrained
    GRU correction leaves the accumulated evidence: its verdict on each lift is the sensor
    fusion run's summed log-probabilities. The two runs step the same ops through other
    modules, so the probabilities are compared within a tolerance: float32 rounding (~1e-7)
    grown over a few dozen Adam steps stays far under 1e-3, while a net trained otherwise
    (another order, another loss) differs by O(0.1)."""
    lifts = ["data.split.method=recording", "~logger"]
    arms = ["strategy.net.dense_arms=per_sense"]  # the temporal strategy's frame encoder
    cfg = train_config(tiny_cache_cfg, tmp_path / "s", "sensor_fusion", [*lifts, *arms])
    sf = run(cfg, tmp_path / "f")
    frames_only = ["strategy.frame_epochs=2", "strategy.epochs=0"]
    cfg = train_config(tiny_cache_cfg, tmp_path / "s", "temporal", [*lifts, *frames_only])
    temporal = run(cfg, tmp_path / "t")
    classes = sf["class_names"]

    def rows_of(run_dir):
        with open(run_dir / "predictions.csv", newline="") as f:
            by_lift = defaultdict(list)
            for r in csv.DictReader(f):
                by_lift[r["recording"]].append(r)
        return {k: sorted(v, key=lambda r: int(r["stamp_ns"])) for k, v in by_lift.items()}

    frame, seq = rows_of(tmp_path / "f"), rows_of(tmp_path / "t")
    assert sorted(frame) == sorted(seq) and len(seq) >= 2
    for rec, rs in frame.items():
        log_probs = np.log([[float(r[f"prob_{c}"]) for c in classes] for r in rs]).mean(0)
        summed = np.exp(log_probs - log_probs.max())
        summed /= summed.sum()
        last = seq[rec][-1]
        own = np.array([float(last[f"prob_{c}"]) for c in classes])
        np.testing.assert_allclose(own, summed, atol=1e-3, err_msg=rec)
    assert temporal["sequential"] is True


def _per_sense_path(sense_heads: bool = False) -> TemporalInference:
    """A temporal path over ``_net`` with an arm per sense, in training mode."""
    net = _net(dense_arms="per_sense", sense_heads=sense_heads).train()
    return TemporalInference(net, ["a", "b"], SHAPES)


def test_the_temporal_loss_is_sensor_fusions_in_frame_epochs_plus_the_verdicts_after():
    """With sense heads (``strategy.sense_loss``): in a frame epoch the temporal module's loss
    is the sensor fusion module's on the same frame encoder (its evidence and its heads); in
    a lift epoch the verdicts' cross-entropy is added. Other call paths to the same ops:
    TOL."""
    model = _per_sense_path(sense_heads=True)
    net, shapes = model.net, model.shapes
    temporal = TemporalModule(model, frame_epochs=1, sense_loss=0.4)
    frames = SensorFusionModule(
        SensorFusionInference(net.frame, ["a", "b"], shapes), sense_loss=0.4
    )
    for module in (temporal, frames):
        module.on_train_epoch_start()
    batch = {
        "a": torch.randn(12, 5),
        "b": torch.randn(12, 3),
        present_key("b"): torch.arange(12) % 3 > 0,  # sense b of some samples failed
        "label": torch.randint(0, 4, (12,)),
        LIFT_KEY: torch.tensor([0] * 5 + [1] * 7),
    }
    frame_loss = frames.train_loss(batch)
    torch.testing.assert_close(temporal.train_loss(batch), frame_loss, rtol=0, atol=TOL)
    temporal.frame_epochs = 0  # epoch 0 is now a lift epoch
    scores, _ = model.outputs(batch)
    verdicts = torch.nn.functional.cross_entropy(scores, batch["label"])
    torch.testing.assert_close(temporal.train_loss(batch), verdicts + frame_loss, rtol=0, atol=TOL)


def test_lift_sense_dropout_false_drops_senses_in_the_frame_epochs_only():
    model = _per_sense_path()
    batch = {  # large inputs: an untrained net's logits far from uniform
        "a": 30 * torch.randn(40, 5),
        "b": 30 * torch.randn(40, 3),
        "label": torch.randint(0, 4, (40,)),
        LIFT_KEY: torch.arange(40) // 4,  # 10 lifts of 4 samples
    }

    def loss(frame_epochs: int, of=batch, **dropout) -> torch.Tensor:
        module = TemporalModule(model, frame_epochs=frame_epochs, **dropout)
        module.on_train_epoch_start()
        torch.manual_seed(1)  # the same masks
        return module.train_loss(of)

    torch.manual_seed(1)
    dropped = drop_senses(batch, ["a", "b"], 0.5)
    assert not all(dropped[present_key(m)].all() for m in ("a", "b"))
    for frame_epochs in (0, 1):  # a lift epoch (epoch 0 >= 0 frame epochs), a frame epoch
        whole, masked = loss(frame_epochs), loss(frame_epochs, of=dropped)
        assert abs(float(whole - masked)) > 100 * TOL  # the test can tell them apart
        frames_only = loss(frame_epochs, sense_dropout=0.5, lift_sense_dropout=False)
        always = loss(frame_epochs, sense_dropout=0.5)  # lift_sense_dropout: true
        torch.testing.assert_close(always, masked, rtol=0, atol=TOL)
        expected = masked if frame_epochs else whole
        torch.testing.assert_close(frames_only, expected, rtol=0, atol=TOL)


def test_the_robust_temporal_preset_trains_with_its_settings(tiny_cache_cfg, tmp_path):
    """strategy=robust_temporal: robust_fusion's frame training (paired dropout, sense heads)
    in the frame epochs, whole senses in the lift epochs; its run says so, and its checkpoint
    holds the frame encoder's heads."""
    cfg = train_config(
        tiny_cache_cfg, tmp_path / "s", "robust_temporal", ["data.split.method=recording"]
    )
    m = run(cfg, tmp_path / "r")
    assert m["strategy"] == "robust_temporal" and m["sequential"] is True
    settings = {k: m["config"][f"strategy.{k}"] for k in ("sense_dropout", "sense_loss")}
    assert settings == {"sense_dropout": 0.3, "sense_loss": 0.1}
    assert m["config"]["strategy.lift_sense_dropout"] is False
    state = torch.load(tmp_path / "r" / FINAL_CHECKPOINT, weights_only=True)
    assert any(".sense_heads." in k for k in state)


def test_temporal_sense_heads_need_an_arm_per_sense(tiny_cache_cfg, tmp_path):
    arms = ["strategy.net.dense_arms=joint", "strategy.sense_loss=0.1"]
    cfg = train_config(
        tiny_cache_cfg, tmp_path / "s", "temporal", ["data.split.method=recording", *arms]
    )
    with pytest.raises(StrategyError, match=r"set strategy.net.dense_arms=per_sense"):
        run(cfg, tmp_path / "r")


def _per_lift(run_dir) -> dict[str, bool]:
    """Whether each held-out lift's last sample (its verdict on the whole lift) is right."""
    with open(run_dir / "predictions.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    lifts = defaultdict(list)
    for r in rows:
        lifts[r["recording"]].append(r)
    return {
        rec: (last := max(rs, key=lambda r: int(r["stamp_ns"])))["pred"] == last["label"]
        for rec, rs in lifts.items()
    }


@pytest.mark.slow
@pytest.mark.parametrize("strategy", SEQUENTIAL)
def test_the_temporal_strategy_reaches_the_per_lift_bayes_accuracy(
    known_answer, tmp_path, strategy
):
    """Frames drawn i.i.d. given the class: the per-lift Bayes accuracy is near 100 %, and the
    temporal model's own verdicts, pooled over the validation lifts of seeds 0-2, reach 95 %."""
    right, bayes, data = [], [], known_answer["data"]
    # temporal mid fusion stacks unimodal nets: the paper's fixed epochs, in-sample (the
    # default recipe's selection on these long lifts is minutes of the suite per seed)
    own = [] if strategy == "temporal" else [*QUICK_NETS, "stacking=in_sample"]
    for seed in range(3):
        split = ["data.split.method=recording", f"seed={seed}"]
        bayes.append(knownanswer.lifts_held_out_bayes_accuracy(data, seed, ["proprio", "tactile"]))
        cfg = known_answer_config(
            known_answer, strategy, ["~logger", *split, *QUICK[strategy], *ONE_VALIDATION, *own]
        )
        m = run(cfg, tmp_path / str(seed))
        assert m["sequential"] is True and m["lifts_held_out"] is True
        right += _per_lift(tmp_path / str(seed)).values()
    print("known answer, per lift: bayes", bayes, strategy, np.mean(right), len(right))
    assert min(bayes) >= 0.95  # the data allows it
    assert np.mean(right) >= 0.95, (np.mean(right), len(right))


@pytest.mark.slow
@pytest.mark.parametrize("strategy", SEQUENTIAL)
def test_a_temporal_run_is_predicted_reported_and_corrupted_like_the_rest(
    tiny_cache_cfg, tiny_dataset, tmp_path, strategy
):
    from fillsense.apps.predict import predict
    from fillsense.apps.robustness import evaluate_run
    from fillsense.reporting.sweep import report
    from fillsense.rundir.load import load_run

    sweep = tmp_path / "sweep"
    cfg = train_config(tiny_cache_cfg, tmp_path / "s", strategy, ["data.split.method=recording"])
    m = run(cfg, sweep / strategy)
    assert m["sequential"] is True
    loaded = load_run(sweep / strategy)
    split = json.loads((sweep / strategy / "split.json").read_text())
    bag = next(
        p for p in (tiny_dataset / "recordings").iterdir() if p.name == split["val_recordings"][0]
    )
    (result,) = predict(loaded, [bag], tiny_dataset / "annotations.json")
    own = result["verdict"]["own"]
    # the verdict of a recording predicted alone is its last sample's, as in validation
    with open(sweep / strategy / "predictions.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["recording"] == result["recording"]]
    last = max(rows, key=lambda r: int(r["stamp_ns"]))
    assert own["class"] == last["pred"]
    assert abs(own["confidence"] - float(last["confidence"])) < 1e-4
    rob = evaluate_run(loaded, ["tactile"])
    assert {r["corruption"] for r in rob} >= {"missing"}
    report(sweep, plots=False)
    md = (sweep / "report.md").read_text()
    assert "its own (read the lift so far)" in md

"""Sense dropout: a per-sample missing-sense mask, one path with a sense missing from the
whole batch, and trained fusions that drop senses per training sample."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from conftest import train_config
from fillsense.apps.train import run
from fillsense.formats.batch_keys import LIFT_KEY, present_key
from fillsense.nets import build_mlp, build_sensor_fusion
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import (
    MidFusionInference,
    SensorFusionInference,
    VoteInference,
    drop_senses,
    keep_mask,
    paired,
)
from fillsense.strategies.modules import Classifier, MidFusionModule, SensorFusionModule
from fillsense.strategies.voting import VOTE_RULES

# Two paths to the same numbers (other batch shapes): float32 sums in another order.
TOL = 1e-5


def test_a_keep_mask_keeps_each_sense_at_its_rate_and_at_least_one():
    torch.manual_seed(0)
    keep = keep_mask(20_000, 3, 0.5)
    assert keep.any(1).all()
    # kept: 1 - p, plus the share of rows that drew none and got this sense back (p^k / k)
    expected = 0.5 + 0.5**3 / 3
    assert keep.float().mean(0).sub(expected).abs().max() < 0.015
    assert keep_mask(50, 3, 0.0).all()


def _sensor_fusion(**net) -> SensorFusionInference:
    torch.manual_seed(0)
    net = build_sensor_fusion(
        dims={"proprio": (6,), "tactile": (4,)},
        images=[],
        num_classes=3,
        conv_blocks=1,
        channels=4,
        conv_dense=8,
        arm=[8],
        join=8,
        head=[8],
        **net,
    )
    return SensorFusionInference(net, ["proprio", "tactile"], {"proprio": (6,), "tactile": (4,)})


def _mid_fusion() -> MidFusionInference:
    torch.manual_seed(1)
    nets = {
        m: build_mlp(in_dim=d, num_classes=3, hidden=[5])
        for m, d in (("proprio", 6), ("tactile", 4))
    }
    return MidFusionInference(nets, build_mlp(in_dim=6, num_classes=3, hidden=[7]), 3)


def _vote(rule: str):
    def make() -> VoteInference:
        torch.manual_seed(2)
        nets = {
            m: build_mlp(in_dim=d, num_classes=3, hidden=[5])
            for m, d in (("proprio", 6), ("tactile", 4))
        }
        return VoteInference(nets, VOTE_RULES[rule](), torch.tensor([0.2, 0.3, 0.5]))

    return make


@pytest.mark.parametrize(
    "make", [_sensor_fusion, _mid_fusion, _vote("hard"), _vote("soft"), _vote("product")]
)
def test_a_masked_samples_sense_is_missing_as_if_the_batch_lacked_it(make):
    model = make().eval()
    batch = {"proprio": torch.randn(8, 6), "tactile": torch.randn(8, 4)}
    present = torch.tensor([True, False] * 4)
    with torch.no_grad():
        masked = model(batch | {present_key("tactile"): present})
        full = model(batch)
        without = model({"proprio": batch["proprio"]})
    assert torch.allclose(masked[present], full[present], atol=TOL)
    assert torch.allclose(masked[~present], without[~present], atol=TOL)
    assert not torch.allclose(full[~present], without[~present], atol=TOL)


def test_dropped_senses_combine_with_the_batchs_own_masks():
    torch.manual_seed(0)
    batch = {"a": torch.zeros(1000, 2), "b": torch.zeros(1000, 2)}
    batch[present_key("b")] = torch.arange(1000) % 2 == 0
    out = drop_senses(batch, ["a", "b"], 0.5)
    a, b = out[present_key("a")], out[present_key("b")]
    assert not b[1::2].any()  # missing stays missing
    assert 0.4 < a.float().mean() < 0.85 and 0.2 < b[::2].float().mean() < 0.85


def test_mid_fusion_training_drops_whole_blocks_to_uniform():
    model = _mid_fusion()
    seen = []
    model.fusion = nn.Sequential(nn.Identity())
    model.fusion.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    module = MidFusionModule(model, optimizer=None, step_rows=4, sense_dropout=0.5)
    torch.manual_seed(0)
    features = torch.rand(400, 6)
    batch = {"features": features, "label": torch.zeros(400, dtype=torch.long)}
    module.train_logits(module.with_dropout(batch))
    blocks, orig = seen[0].view(400, 2, 3), features.view(400, 2, 3)
    dropped = (blocks - 1 / 3).abs().amax(-1) < 1e-7
    assert torch.allclose(blocks[~dropped], orig[~dropped], atol=TOL)
    assert not dropped.all(1).any() and 0.3 < dropped.float().mean() < 0.6


def test_mid_fusion_features_of_whole_lifts_drop_a_sense_for_the_whole_lift():
    # temporal mid fusion's batches: the features of whole lifts, each with its lift id
    module = MidFusionModule(_mid_fusion(), optimizer=None, sense_dropout=0.5)
    torch.manual_seed(0)
    lift = torch.repeat_interleave(torch.arange(100), 4)
    features = torch.rand(400, 6)
    batch = {"features": features, "label": torch.zeros(400, dtype=torch.long), LIFT_KEY: lift}
    out = module.dropped(batch)
    dropped = ((out["features"].view(400, 2, 3) - 1 / 3).abs().amax(-1) < 1e-7).view(100, 4, 2)
    assert (dropped == dropped[:, :1]).all()  # one mask per lift
    assert not dropped[:, 0].all(1).any() and 0.3 < dropped.float().mean() < 0.6


def test_a_paired_batch_holds_the_whole_rows_then_their_dropped_copy():
    torch.manual_seed(0)
    lift = torch.tensor([0, 0, 0, 3, 3, 5])  # three lifts, each one run of rows
    batch = {"a": torch.arange(6.0), "b": -torch.arange(6.0), "label": lift % 2, LIFT_KEY: lift}
    batch[present_key("b")] = torch.tensor([True, True, True, True, False, True])
    dropped = drop_senses(batch, ["a", "b"], 0.5)
    both = paired(batch, dropped)
    assert set(both) == set(dropped)
    # the values travel as copies; a tolerance all the same (1e-6 on values 0-5)
    for k in ("a", "b"):
        torch.testing.assert_close(both[k], torch.cat([batch[k], batch[k]]), rtol=0, atol=1e-6)
    assert both["label"].tolist() == (lift % 2).tolist() * 2
    # the whole half keeps every sense it had; the copy has the dropout's masks
    assert both[present_key("a")][:6].tolist() == [True] * 6
    assert both[present_key("b")][:6].tolist() == batch[present_key("b")].tolist()
    for m in ("a", "b"):
        assert both[present_key(m)][6:].tolist() == dropped[present_key(m)].tolist(), m
    # the copy's lifts are lifts of their own, each still one run of rows
    assert both[LIFT_KEY].tolist() == [0, 0, 0, 3, 3, 5, 6, 6, 6, 9, 9, 11]


def _loss_and_its_masks(module: Classifier, n: int) -> tuple[torch.Tensor, dict, dict]:
    """A batch of n samples, ``module``'s training loss on it, and the batch with the sense
    masks that loss drew (dropout 0.5, the same seed)."""
    module.on_train_epoch_start()
    torch.manual_seed(3)
    batch = {
        "proprio": torch.randn(n, 6),
        "tactile": torch.randn(n, 4),
        "label": torch.randint(0, 3, (n,)),
    }
    torch.manual_seed(0)
    loss = module.train_loss(batch)
    torch.manual_seed(0)  # the same masks
    return loss, batch, drop_senses(batch, module.model.senses, 0.5)


def test_a_paired_loss_is_the_mean_of_the_whole_and_the_dropped_batch():
    model = _sensor_fusion()
    module = Classifier(model, sense_dropout=0.5, sense_dropout_mode="paired")
    loss, batch, dropped = _loss_and_its_masks(module, 50)
    assert not all(dropped[present_key(m)].all() for m in model.senses)
    whole = nn.functional.cross_entropy(model.logits(batch), batch["label"])
    alone = nn.functional.cross_entropy(model.logits(dropped), batch["label"])
    # one forward over both halves against two: other batch shapes, TOL
    torch.testing.assert_close(loss, (whole + alone) / 2, rtol=0, atol=TOL)
    with pytest.raises(ValueError, match="sense_dropout_mode must be one of"):
        Classifier(model, sense_dropout=0.5, sense_dropout_mode="both")


def test_sense_heads_leave_the_nets_weights_and_output_as_they_were():
    without = _sensor_fusion(dense_arms="per_sense")
    with_heads = _sensor_fusion(dense_arms="per_sense", sense_heads=True)
    own = with_heads.net.state_dict()
    assert sorted(own) == sorted(
        [
            *without.net.state_dict(),
            *(f"sense_heads.{m}.{p}" for m in ("proprio", "tactile") for p in ("weight", "bias")),
        ]
    )
    # The same draws in the same order: a head created before the others would shift every
    # draw by O(0.1), far beyond TOL, which leaves room for the init's float arithmetic.
    for k, v in without.net.state_dict().items():
        torch.testing.assert_close(own[k], v, rtol=0, atol=TOL, msg=k)
    torch.manual_seed(4)
    batch = {"proprio": torch.randn(9, 6), "tactile": torch.randn(9, 4)}
    logits, per_sense = with_heads.sense_logits(batch)
    # the fused output through sense_logits and through the plain path: TOL
    torch.testing.assert_close(logits, without.logits(batch), rtol=0, atol=TOL)
    assert sorted(per_sense) == ["proprio", "tactile"]
    assert all(z.shape == (9, 3) for z in per_sense.values())
    with pytest.raises(ValueError, match="sense heads need an arm per sense"):
        _sensor_fusion(sense_heads=True)  # the joint arm: the two senses share it


def test_the_sense_heads_loss_counts_each_sense_where_it_is_present():
    model = _sensor_fusion(dense_arms="per_sense", sense_heads=True)
    module = SensorFusionModule(model, sense_loss=0.4, sense_dropout=0.5)
    loss, batch, dropped = _loss_and_its_masks(module, 40)
    logits, per_sense = model.sense_logits(dropped)
    own = []
    for m in ("proprio", "tactile"):
        rows = dropped[present_key(m)]
        assert 0 < rows.sum() < 40
        own.append(nn.functional.cross_entropy(per_sense[m][rows], batch["label"][rows]))
    expected = nn.functional.cross_entropy(logits, batch["label"]) + 0.4 * torch.stack(own).mean()
    # a masked sum over the rows against a mean over the selected ones: TOL
    torch.testing.assert_close(loss, expected, rtol=0, atol=TOL)
    # without the weight the loss is the fused output's alone, as Classifier's (the same
    # ops through another call path: TOL)
    plain = SensorFusionModule(model, sense_loss=0.0)
    plain.on_train_epoch_start()
    torch.testing.assert_close(
        plain.train_loss(batch),
        nn.functional.cross_entropy(model.logits(batch), batch["label"]),
        rtol=0,
        atol=TOL,
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("strategy.sense_dropout=1.0", r"strategy.sense_dropout must be a probability in \[0, 1\)"),
        ("strategy.sense_dropout_mode=both", r"strategy.sense_dropout_mode must be one of"),
        ("strategy.sense_loss=-1", r"strategy.sense_loss must be a number >= 0"),
        ("strategy.sense_loss=0.3", r"set strategy.net.dense_arms=per_sense"),
    ],
)
def test_a_bad_sense_dropout_is_named(tiny_cache_cfg, tmp_path, override, message):
    cfg = train_config(tiny_cache_cfg, tmp_path / "s", "sensor_fusion", [override])
    with pytest.raises(StrategyError, match=message):
        run(cfg, tmp_path / "r")


@pytest.mark.slow
def test_sensor_fusion_trains_with_sense_dropout(tiny_cache_cfg, tmp_path):
    """The same seed with and without dropout, and the robot's preset (strategy=robust_fusion:
    per-sense arms, paired dropout, sense heads): other training (the masks and the heads'
    loss reach the net), every run finishes and says its setting."""
    acc = {}
    settings = [
        ("sensor_fusion", 0.0, "replace", 0.0),
        ("sensor_fusion", 0.5, "replace", 0.0),
        ("sensor_fusion", 0.5, "paired", 0.0),
        ("robust_fusion", 0.3, "paired", 0.1),  # its own settings
    ]
    for strategy, p, mode, w in settings:
        own = (
            []
            if strategy == "robust_fusion"
            else [
                f"strategy.sense_dropout={p}",
                f"strategy.sense_dropout_mode={mode}",
            ]
        )
        cfg = train_config(
            tiny_cache_cfg, tmp_path / "store", strategy, ["modalities=[tactile,proprio]", *own]
        )
        out = tmp_path / f"{strategy}{p}{mode}"
        run(cfg, out)
        m = json.loads((out / "metrics.json").read_text())
        assert m["strategy"] == strategy
        assert m["config"]["strategy.sense_dropout"] == p
        assert m["config"]["strategy.sense_dropout_mode"] == mode
        assert m["config"]["strategy.sense_loss"] == w
        assert m["config"]["strategy.net.dense_arms"] == (
            "per_sense" if strategy == "robust_fusion" else "joint"
        )
        acc[strategy, p, mode] = (out / "predictions.csv").read_text()
    assert len(set(acc.values())) == 4

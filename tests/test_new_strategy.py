"""A new strategy is one yaml and one class (docs/architecture.md): a toy 8th,
written by this test into a config folder and a module of its own, trains, predicts, shows
in robustness and in the report, with no file of fillsense changed."""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import pytest

from conftest import train_config
from test_strategies import _check_files

TOY_MODULE = '''
"""A toy strategy: one linear layer over the concatenated vector senses."""
import functools

import torch
from torch import nn

from fillsense.strategies.inference import Inference, batch_length, missing_input, scored
from fillsense.strategies.kinds import Strategy
from fillsense.strategies.modules import Classifier


class LinearInference(Inference):
    def __init__(self, widths, num_classes):
        super().__init__()
        self.widths = dict(sorted(widths.items()))
        self.senses = list(self.widths)
        self.linear = nn.Linear(sum(self.widths.values()), num_classes)

    def logits(self, batch):
        n = batch_length(batch, self.senses)
        parts = [
            batch[m] if m in batch else missing_input(n, (w,), batch[next(iter(batch))])
            for m, w in self.widths.items()
        ]
        return self.linear(torch.cat(parts, 1))

    def evaluate(self, batch):
        return scored(self.logits(batch))


class Linear(Strategy):
    trains = True

    def __init__(self, *, name, modalities, lr, epochs):
        super().__init__(name=name, modalities=modalities)
        self.lr, self._epochs = lr, epochs

    @property
    def epochs(self):
        return int(self._epochs)

    def unimodal_nets(self, modalities):
        return []

    def inference(self, cfg, spec, nets, dm):
        return LinearInference({m: spec.dims[m][0] for m in spec.senses}, spec.num_classes)

    def module(self, model):
        return Classifier(model, optimizer=functools.partial(torch.optim.SGD, lr=self.lr))

    def own_net(self, model):
        return model.linear

    def train_loader(self, cfg, dm, nets, senses, world_size):
        return lambda: dm.loader(dm.train_rows, True, 32)
'''

TOY_CONFIG = """
# The toy strategy of tests/test_new_strategy.py.
_target_: toy_linear.Linear
name: linear
modalities: [proprio, tactile]
lr: 0.05
epochs: 20
"""


@pytest.fixture
def toy(tmp_path: Path, monkeypatch) -> Path:
    """The toy's config folder (``strategy/linear.yaml``); its module on the import path."""
    conf, code = tmp_path / "conf", tmp_path / "code"
    (conf / "strategy").mkdir(parents=True)
    code.mkdir()
    (conf / "strategy" / "linear.yaml").write_text(textwrap.dedent(TOY_CONFIG))
    (code / "toy_linear.py").write_text(TOY_MODULE)
    monkeypatch.syspath_prepend(str(code))
    return conf


@pytest.mark.slow
def test_a_toy_strategy_trains_predicts_and_shows_in_robustness_and_the_report(
    toy, tiny_cache_cfg, tiny_dataset, tmp_path
):
    from fillsense.apps.predict import predict
    from fillsense.apps.report import main as report
    from fillsense.apps.robustness import main as robustness
    from fillsense.apps.train import run
    from fillsense.rundir.load import load_run

    sweep, store = tmp_path / "sweep", tmp_path / "store"
    searchpath = [f"hydra.searchpath=[file://{toy}]"]
    cfg = train_config(tiny_cache_cfg, store, "linear", searchpath)
    assert cfg.strategy.epochs == 2  # shrunk as a strategy that trains: its kind says so
    toy_run, tactile_run = sweep / "strategy=linear", sweep / "strategy=tactile"
    metrics = run(cfg, toy_run)
    assert not list(store.glob("*.pt"))  # it asked for no unimodal net
    _check_files(toy_run, "linear", ["proprio", "tactile"])  # trainer.fit ran: last.ckpt
    assert metrics["undecided_rate"] is None and metrics["ece"] is not None
    run(train_config(tiny_cache_cfg, store, "tactile"), tactile_run)

    # predict: the run loads back through the toy's skeleton
    recording = sorted((tiny_dataset / "recordings").iterdir())[0]
    (result,) = predict(load_run(toy_run), [recording], tiny_dataset / "annotations.json")
    assert result["samples"] > 0
    assert result["verdict"]["log_prob"]["class"] in metrics["class_names"]

    # robustness: its curves, a missing sense included, level 0 its own accuracy
    assert robustness([str(toy_run), "--out", str(tmp_path / "robust")]) == 0
    with open(tmp_path / "robust" / "robustness.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["strategy"] == "linear"]
    assert {r["corrupted"] for r in rows} == {"proprio", "tactile"}
    assert {r["corruption"] for r in rows} >= {"gaussian", "dropout", "missing"}
    clean = [float(r["accuracy"]) for r in rows if r["corruption"] == "gaussian"]
    assert clean[0] == pytest.approx(metrics["accuracy"])

    # the report: a row of its own, after the strategies of the experiments' lists
    assert report([str(sweep)]) == 0
    with open(sweep / "table.csv") as f:
        strategies = [r["strategy"] for r in csv.DictReader(f)]
    assert strategies == ["tactile", "linear"]
    assert "linear" in (sweep / "report.md").read_text()
    assert json.loads((toy_run / "model.json").read_text())["kind"] == "toy_linear.Linear"

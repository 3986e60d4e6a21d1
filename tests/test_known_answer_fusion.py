"""A known answer where fusion can lose (issue #46, tests/knownanswer_weak.py): one
informative sense (grip) and three weak 40-joint ones, whose uninformative joints carry a
large offset per recording; 36 recordings, three container instances. Every fusion a user
runs, composed through Hydra, with lifts held out (split by recording) and with whole
instances held out (fold 0 of 3): mid fusion, sensor fusion and the stacked ensemble each at
least the best single sense minus 1 point, the ensemble within 3 points of the Bayes rule
over all senses (the nuisance integrated out) on the same validation rows. The votes are
printed, not held. What does not hold today is a strict xfail (it fails the day it holds,
and the mark must go): mid and sensor fusion against the best sense, and the ensemble
against Bayes with instances held out.

The recipe is the default one (unimodal=selected). Validated on 240 samples (8 lifts) and
360 (12 lifts, one instance): a sample's neighbours share its lift's offset, so a point here
is not the tight point of independent samples. The margins are the issue's."""

from __future__ import annotations

import os

import pytest

import knownanswer_weak
from conftest import FEWER_ROUNDS, searched_data_config, shared_by_workers
from fillsense.apps.train import run
from fillsense.data import build_datamodule

# Not yet in make test: its 20 runs (4 senses' selections, fold nets and fusions, twice) took
# 32 min on 2 cores shared at a load of 14 (2026-12-24), far over the suite's budget, and
# the recipe that would shrink it is not measured; run it with
#   FILLSENSE_KNOWN_ANSWER_FUSION=1 .venv/bin/python -m pytest tests/test_known_answer_fusion.py -s
pytestmark = pytest.mark.skipif(
    os.environ.get("FILLSENSE_KNOWN_ANSWER_FUSION") != "1",
    reason="about 30 min on 2 cores: set FILLSENSE_KNOWN_ANSWER_FUSION=1 to run it",
)
BEST_SENSE_MARGIN = 0.01
BAYES_MARGIN = 0.03
RECIPE = ["~logger", FEWER_ROUNDS]
PROTOCOLS = {
    "lifts held out": [],
    "instances held out": [
        "data.split.method=group",
        "data.split.group=instance",
        "data.split.folds=3",
        "data.split.fold=0",
    ],
}
HELD = ("mid_fusion", "sensor_fusion", "ensemble")  # held to the margins (the fusions: xfail)
REPORTED = ("hard_vote", "soft_vote", "product_vote")


@pytest.fixture(scope="session")
def weak_senses(tmp_path_factory) -> dict:
    """The recordings, their data config in a Hydra search path, the cache built once."""
    from pathlib import Path

    from fillsense.ingest import ingest, ingest_settings, parse_data_config

    def build(root: Path) -> dict:
        dataset = knownanswer_weak.write_dataset(root / "dataset")
        conf = knownanswer_weak.write_config_dir(root / "conf", dataset, root / "cache")
        data = knownanswer_weak.data_config(dataset, root / "cache")
        ingest(ingest_settings(parse_data_config({**data, "seed": 0})), progress=False)
        return {"root": str(root), "conf": str(conf), "data": data}

    found = shared_by_workers(tmp_path_factory, "knownanswer_weak", build)
    return {"root": Path(found["root"]), "conf": Path(found["conf"]), "data": found["data"]}


def _validation_bayes(data: dict, split: list[str]) -> float:
    overrides = dict(o.split("=", 1) for o in split)
    given = {k.removeprefix("data.split."): v for k, v in overrides.items()}
    given = {k: int(v) if k in ("folds", "fold") else v for k, v in given.items()}
    dm = build_datamodule({**data, "seed": 0, "split": {**data["split"], **given}})
    dm.setup("fit")
    return knownanswer_weak.validation_bayes(dm, list(knownanswer_weak.SENSES))


@pytest.fixture(scope="module", params=list(PROTOCOLS))
def measured(request, weak_senses, tmp_path_factory) -> dict:
    """Every strategy's accuracy under one protocol (one store: each net trained once), the
    validation rows' Bayes accuracy over all senses and the ensemble's weights."""
    protocol = request.param
    split, out = PROTOCOLS[protocol], tmp_path_factory.mktemp("runs")
    got, weights = {}, None
    for strategy in (*knownanswer_weak.SENSES, *REPORTED, *HELD):
        sense = strategy in knownanswer_weak.SENSES
        extra = [*RECIPE, *split, *([f"modalities=[{strategy}]"] if sense else [])]
        cfg = searched_data_config(
            weak_senses["conf"],
            "knownanswer_weak",
            weak_senses["root"] / "store",
            "unimodal" if sense else strategy,
            extra,
        )
        metrics = run(cfg, out / strategy)
        got[strategy] = metrics["accuracy"]
        weights = metrics.get("ensemble", weights)
    bayes = _validation_bayes(weak_senses["data"], split)
    best = max(knownanswer_weak.SENSES, key=got.get)
    table = {s: round(100 * a, 1) for s, a in got.items()}
    print(f"{protocol}: Bayes {100 * bayes:.1f}, best sense {best}", table, "ensemble:", weights)
    return {"protocol": protocol, "got": got, "bayes": bayes, "best": best, "table": table}


@pytest.mark.slow
def test_the_ensemble_does_not_lose_to_the_best_sense(measured):
    got, best, table = measured["got"], measured["best"], measured["table"]
    assert got["ensemble"] >= got[best] - BEST_SENSE_MARGIN, (measured["protocol"], best, table)


@pytest.mark.slow
def test_the_ensemble_is_near_bayes(measured, request):
    if measured["protocol"] == "instances held out":
        # seed 0: 72.5 against Bayes 75.8 on these rows (grip's own Bayes 72.8): the weak
        # senses' 3 points are not learnt from two training instances (24 lifts)
        request.applymarker(pytest.mark.xfail(strict=True, reason="issue 46: 3.3 points short"))
    got, table = measured["got"], measured["table"]
    assert got["ensemble"] >= measured["bayes"] - BAYES_MARGIN, (measured["bayes"], table)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 46: sensor fusion memorises the weak senses' recording offsets (41.2 % "
    "against grip's 73.3 with lifts held out, 38.3 against 70.8 with instances held out), mid "
    "fusion's stacker trained on two-fold out-of-fold inputs loses with instances held out "
    "(49.2); not fixed yet",
)
def test_mid_and_sensor_fusion_do_not_lose_to_the_best_sense(measured):
    got, best, table = measured["got"], measured["best"], measured["table"]
    for strategy in ("mid_fusion", "sensor_fusion"):
        assert got[strategy] >= got[best] - BEST_SENSE_MARGIN, (strategy, best, table)

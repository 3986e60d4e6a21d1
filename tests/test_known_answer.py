"""A known answer (issue #12): bags of another robot (one WrenchStamped per finger, a
30-joint JointState of which the config reads 10) with class-conditional Gaussian features,
whose Bayes-optimal accuracy the test computes. With the default recipe every unimodal net
and the product vote come within 3 points of it and within 1 point of a logistic regression
fitted on the same cached features and split."""

from __future__ import annotations

import pytest

import knownanswer
from conftest import known_answer_config
from fillsense.apps.train import run
from fillsense.data import build_datamodule

BAYES_MARGIN = 0.03  # issue #12's target
# Issue #22's: the default recipe, which chooses the capacity (a linear model among its
# candidates), within 1 point of a logistic regression on the same cached features and
# split, on every seed 0-2 (docs/measurements/2026-12-17.md; this test runs seed 0). On ~1100
# validation samples two good classifiers that disagree on ~8 % of them differ by ~0.8 points
# (one standard error) by chance alone, so this is as tight as the data can tell.
LOGISTIC_MARGIN = 0.01


@pytest.mark.slow
def test_nets_reach_the_bayes_accuracy_of_known_answer_data(known_answer, tmp_path):
    dm = build_datamodule({**known_answer["data"], "seed": 0})
    dm.setup("fit")
    ref = {
        "tactile": knownanswer.validation_reference(dm, ["tactile"]),
        "proprio": knownanswer.validation_reference(dm, ["proprio"]),
        "fusion": knownanswer.validation_reference(dm, ["proprio", "tactile"]),
    }
    got = {}
    # the product vote is the fusion that the data's answer is known for (the senses are
    # independent given the class); the other fusions are measured in docs/measurements/
    for strategy in ("tactile", "proprio", "product_vote"):
        mods = [] if strategy in ("tactile", "proprio") else ["modalities=[tactile,proprio]"]
        cfg = known_answer_config(known_answer, strategy, ["~logger", *mods])
        got[strategy] = run(cfg, tmp_path / strategy)["accuracy"]
    table = {s: round(100 * a, 1) for s, a in got.items()}
    print("known answer:", ref, table)
    for sense in ("tactile", "proprio"):
        assert got[sense] >= ref[sense]["bayes"] - BAYES_MARGIN, (sense, ref, table)
        assert got[sense] >= ref[sense]["logistic"] - LOGISTIC_MARGIN, (sense, ref, table)
    # the Bayes-consistent vote on senses independent given the class
    assert got["product_vote"] >= ref["fusion"]["bayes"] - BAYES_MARGIN, (ref, table)
    assert got["product_vote"] >= ref["fusion"]["logistic"] - LOGISTIC_MARGIN, (ref, table)


@pytest.mark.slow
def test_containers_held_out_by_3_fold_cross_validation_end_to_end(
    known_answer_containers, tmp_path
):
    """A grouped split by the manifest's container column over 3 folds: every strategy trains
    on two containers and is validated on the third, and the report pools the folds, with no
    code change (the known-answer signal does not depend on the container)."""
    import csv
    import json

    from fillsense.reporting.sweep import report

    split = ["data.split.method=group", "data.split.group=container", "data.split.folds=3"]
    quick = ["~logger", "unimodal=paper", "unimodal.tactile.epochs=1", "unimodal.proprio.epochs=1"]
    sweep = tmp_path / "sweep"
    strategies = ("tactile", "proprio", "hard_vote", "soft_vote", "product_vote")
    for strategy in (*strategies, "mid_fusion", "sensor_fusion"):
        trains = strategy in ("mid_fusion", "sensor_fusion")
        for fold in range(3) if strategy == "tactile" else [1]:
            extra = [*split, f"data.split.fold={fold}", *quick]
            extra += ["strategy.epochs=1", "stacking.folds=2"] if trains else []
            run_dir = sweep / f"{strategy}_fold{fold}"
            m = run(known_answer_config(known_answer_containers, strategy, extra), run_dir)
            assert (m["split"], m["folds"], m["fold"], m["lifts_held_out"]) == (
                "group=container",
                3,
                fold,
                True,
            )
            info = json.loads((run_dir / "split.json").read_text())
            manifest = knownanswer.containers(known_answer_containers["dataset"])
            held = {manifest[r] for r in info["val_recordings"]}
            trained = {manifest[r] for r in set(manifest) - set(info["val_recordings"])}
            assert len(held) == 1 and not held & trained, (strategy, fold, held)
    report(sweep, plots=False)
    with open(sweep / "table.csv") as f:
        table = {r["strategy"]: r for r in csv.DictReader(f)}
    assert set(table) == {*strategies, "mid_fusion", "sensor_fusion"}
    assert {r["split"] for r in table.values()} == {"group=container, 3 folds"}
    assert table["tactile"]["n_runs"] == "3" and table["tactile"]["per_lift_mean"]
    md = (sweep / "report.md").read_text()
    assert "whole containers held out (split=group, group=container), 3 folds" in md
    assert "## Per fold" in md

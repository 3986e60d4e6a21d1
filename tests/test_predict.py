"""Classifying new recordings with a trained run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import knownanswer
from conftest import FIXTURES, known_answer_config, run_main, train_config
from fillsense.apps.predict import PredictError, format_table, predict
from fillsense.apps.train import run
from fillsense.rundir.load import RunError, TrainedRun, load_run, pick_run

# The paper's recipe, a few epochs: a lift's verdict sums ~100 frames, so modest nets suffice.
PAPER_RECIPE_QUICK = ["unimodal=paper", "unimodal.tactile.epochs=2", "unimodal.proprio.epochs=2"]


@pytest.fixture(scope="module")
def trained(tiny_cache_cfg, tmp_path_factory) -> Path:
    """soft_vote over all three senses, recording split: whole lifts are held out."""
    d = tmp_path_factory.mktemp("predict")
    run(train_config(tiny_cache_cfg, d / "store", "soft_vote"), d / "run")
    return d / "run"


@pytest.mark.slow
def test_predict_matches_the_validation_path(trained: Path, tiny_dataset: Path, tmp_path):
    split = json.loads((trained / "split.json").read_text())
    rec = split["val_recordings"][0]
    out = tmp_path / "pred.json"
    proc = run_main(
        "fillsense.predict",
        str(trained),
        str(tiny_dataset / "recordings" / rec),
        "--annotations",
        str(tiny_dataset / "annotations.json"),
        "--output",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert rec in proc.stdout and "summed log-probability" in proc.stdout
    result = json.loads(out.read_text())["recordings"][0]
    with open(trained / "predictions.csv") as f:
        val = [r for r in csv.DictReader(f) if r["recording"] == rec]
    assert [s["stamp_ns"] for s in result["per_sample"]] == [int(r["stamp_ns"]) for r in val]
    assert [s["pred"] for s in result["per_sample"]] == [r["pred"] for r in val]
    assert result["samples"] == len(val)
    verdict = result["verdict"]
    assert 0 < verdict["log_prob"]["confidence"] <= 1
    assert 0 < verdict["majority"]["fraction"] <= 1


@pytest.mark.slow
def test_held_out_lifts_get_the_verdict_the_data_allows(known_answer, tmp_path):
    """On recordings whose answer is known (tests/knownanswer.py: frames i.i.d. given the class,
    so a lift's Bayes verdict sums its frames' log-likelihoods and is right on nearly every
    lift), predict reads the held-out lifts' bags afresh and its verdicts are as good as the
    data allows. The tiny simulated dataset cannot say this: trained on one lift per class its
    verdicts are a draw that changes with the CPU's kernels."""
    cfg = known_answer_config(
        known_answer,
        "soft_vote",
        ["~logger", "data.split.method=recording", "seed=0", *PAPER_RECIPE_QUICK],
    )
    frames = run(cfg, tmp_path / "run")["accuracy"]  # about 80 % of frames right
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    with open(known_answer["dataset"] / "manifest.csv") as f:
        labels = {r["recording"]: r["label"] for r in csv.DictReader(f)}
    held_out = split["val_recordings"]
    bayes = knownanswer.lifts_held_out_bayes_accuracy(
        known_answer["data"], 0, ["proprio", "tactile"]
    )
    results = predict(
        load_run(tmp_path / "run"), [known_answer["dataset"] / "recordings" / r for r in held_out]
    )
    assert [r["recording"] for r in results] == held_out
    right = [r["verdict"]["log_prob"]["class"] == labels[r["recording"]] for r in results]
    majority = [r["verdict"]["majority"]["class"] == labels[r["recording"]] for r in results]
    assert bayes >= 0.95, bayes  # the data allows it
    # 9 held-out lifts of ~100 frames each, most frames right: one wrong verdict is slack
    assert right.count(False) <= 1 and majority.count(False) <= 1, (right, majority, frames)


@pytest.mark.slow
def test_bad_input_is_explained(trained: Path, tiny_dataset: Path, tmp_path):
    run_obj = load_run(trained)
    with pytest.raises(PredictError, match=r"missing topic.*needs \['proprio', 'tactile', "):
        predict(run_obj, [FIXTURES / "rosbag2" / "talker"], tiny_dataset / "annotations.json")
    rec = next((tiny_dataset / "recordings").iterdir())
    with pytest.raises(PredictError, match=r"--annotations.*--fixed-box.*without a camera"):
        predict(run_obj, [rec])
    broken = tmp_path / "run"
    broken.mkdir()
    for f in ("config.yaml", "normalisation.npz", "metrics.json"):
        (broken / f).write_bytes((trained / f).read_bytes())
    info = json.loads((trained / "model.json").read_text()) | {"fillsense_version": "9.0.0"}
    (broken / "model.json").write_text(json.dumps(info))
    with pytest.raises(RunError, match=r"final.pt is missing"):
        load_run(broken)
    (broken / "checkpoints").mkdir()
    (broken / "checkpoints" / "final.pt").write_bytes(
        (trained / "checkpoints" / "final.pt").read_bytes()
    )
    with pytest.raises(RunError, match=r"trained with fillsense 9.0.0"):
        load_run(broken)
    with pytest.raises(RunError, match="nothing_here: no such directory"):
        load_run(tmp_path / "nothing_here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="empty: no trained run"):
        load_run(tmp_path / "empty")


@pytest.mark.slow
def test_a_bag_that_is_not_there_and_the_run_a_sweep_gave(
    trained: Path, tiny_dataset: Path, tmp_path, capsys
):
    """predict names every recording that is not there, before it reads anything; the stream
    of a sweep says which run it picked (as predict and export do)."""
    from fillsense.apps import predict as predict_app
    from fillsense.apps import stream

    there = next((tiny_dataset / "recordings").iterdir())
    gone = [tmp_path / "no_bag", tmp_path / "nor.mcap"]
    assert predict_app.main([str(trained), str(there), *map(str, gone)]) == 2
    err = capsys.readouterr().err
    assert f"error: no such recording: {gone[0]}, {gone[1]} (give rosbag2" in err
    assert "Traceback" not in err
    boxes = str(tiny_dataset / "annotations.json")
    assert stream.main([str(trained.parent), str(there), "--annotations", boxes]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"run: {trained} (the best of 1 runs"), out[:300]
    assert "final: " in out


def test_a_sweep_over_both_splits_gives_a_lifts_held_out_run(tmp_path: Path):
    for name, split, acc in (
        ("s0", "sample", 0.9),
        ("r0", "recording", 0.5),
        ("r1", "recording", 0.6),
    ):
        d = tmp_path / name
        d.mkdir()
        (d / "model.json").write_text("{}")
        (d / "metrics.json").write_text(
            json.dumps({"strategy": "tactile", "split": split, "accuracy": acc})
        )
    path, why = pick_run(tmp_path)
    assert path == tmp_path / "r1"
    assert "split=recording" in why and "not the 1 sample-split runs" in why
    (tmp_path / "r0" / "metrics.json").unlink()
    (tmp_path / "r1" / "metrics.json").unlink()
    path, why = pick_run(tmp_path, "tactile")  # one split only: its best
    assert path == tmp_path / "s0" and "sample-split" not in why


def _finished_run(d: Path, strategy: str, modalities: list[str], seed: int, acc: float) -> None:
    """A run's metrics.json as train writes it (the keys the report reads), and its model."""
    d.mkdir(parents=True)
    (d / "model.json").write_text("{}")
    metrics = {
        "strategy": strategy,
        "modalities": modalities,
        "seed": seed,
        "split": "recording",
        "accuracy": acc,
        "class_names": ["empty", "full"],
        "per_class_accuracy": {"empty": acc, "full": acc},
        "confusion_matrix": [[1, 0], [0, 1]],
        "config": {"data.split.method": "recording", "data.seed": seed},
    }
    (d / "metrics.json").write_text(json.dumps(metrics))


def test_a_strategy_the_sweep_lacks_and_a_run_that_is_not_there(tmp_path: Path, capsys):
    """predict, export and stream: ``--strategy`` with a typo lists the strategies the sweep
    holds (and the nearest); a run path that does not exist says so (not "no trained run")."""
    from fillsense.apps import export, stream
    from fillsense.apps import predict as predict_app

    sweep = tmp_path / "sweep"
    _finished_run(sweep / "a", "soft_vote", ["tactile", "proprio"], 0, 0.7)
    _finished_run(sweep / "b", "tactile", ["tactile"], 0, 0.6)
    bag = str(tmp_path / "bag.mcap")  # never read: the run is refused first
    apps = {
        "predict": (predict_app.main, lambda run: [run, bag]),
        "export": (export.main, lambda run: [run, "--out", str(tmp_path / "out")]),
        "stream": (stream.main, lambda run: [run, bag]),
    }
    for name, (main, argv) in apps.items():
        assert main([*argv(str(sweep)), "--strategy", "soft_vot"]) == 2
        assert capsys.readouterr().err == (
            f"fillsense.{name}: error: {sweep}: no trained run of strategy 'soft_vot' "
            "(did you mean 'soft_vote'?); the sweep holds soft_vote, tactile\n"
        )
        assert main(argv(str(tmp_path / "nowhere"))) == 2
        err = capsys.readouterr().err
        assert err == f"fillsense.{name}: error: {tmp_path / 'nowhere'}: no such directory\n"


def test_a_run_picked_from_a_sweep_is_quoted_beside_its_groups_mean(tmp_path: Path):
    """The best of many runs is a maximum: predict sets its accuracy beside the mean +- std
    over seeds of its group (strategy and senses, as the report groups), and says so."""
    for seed, acc in enumerate([0.70, 0.95]):
        _finished_run(tmp_path / f"tp{seed}", "soft_vote", ["tactile", "proprio"], seed, acc)
    for seed, acc in enumerate([0.60, 0.65]):  # other senses: another group
        _finished_run(tmp_path / f"vt{seed}", "soft_vote", ["vision", "tactile"], seed, acc)
    for seed, acc in enumerate([0.80, 0.50, 0.60]):  # another strategy
        _finished_run(tmp_path / f"t{seed}", "tactile", ["tactile"], seed, acc)
    path, why = pick_run(tmp_path)
    assert path == tmp_path / "tp1"
    assert "95.0 %" in why and "82.5 ± 17.7 %" in why and "2 seeds" in why, why
    assert "optimistic" in why and "tactile+proprio" in why
    info = {"strategy": "soft_vote", "modalities": ["tactile", "proprio"]}
    table = format_table([], TrainedRun(path, None, info, None, {}, picked=why))
    assert "82.5 ± 17.7 %" in table and "optimistic" in table
    path, why = pick_run(tmp_path, "tactile")  # a maximum over seeds is one too
    assert path == tmp_path / "t0"
    assert "80.0 %" in why and "63.3 ± 15.3 %" in why and "optimistic" in why, why

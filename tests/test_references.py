"""The reference learners of a run (issue 45, fillsense.references): fitted on exactly the run's
training rows of its senses' cached features, scored on its validation rows, into
metrics.json's ``reference``; once per (seed, split, senses) in the store; off with
``reference=none``; and right on planted features, so that a wrong fit fails here."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from conftest import WITH_REFERENCES, train_config
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.references import ReferenceSettings, score_learners
from fillsense.references.features import pooled, sample_features, thumbnails
from fillsense.references.fit import Rows
from fillsense.references.learners import HYPERPARAMETERS, hyperparameters
from fillsense.verdicts import lift_verdicts

LEARNERS = ("logistic_regression", "gradient_boosting")
LIFT_LEARNERS = tuple(f"{n}_lifts" for n in LEARNERS)


def _by_hand(probs: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Accuracy, NLL and the 15-bin ECE of class probabilities, written out here."""
    pred, conf = probs.argmax(1), probs.max(1)
    right = pred == y
    bins = np.clip(np.ceil(conf * 15).astype(int) - 1, 0, 14)
    gap = sum(abs(right[bins == b].sum() - conf[bins == b].sum()) for b in range(15))
    nll = -np.log(np.maximum(probs[np.arange(len(y)), y], 1e-12)).mean()
    return {"accuracy": right.mean(), "nll": nll, "ece": gap / len(y)}


def _sklearn(name: str, params: dict):
    if name == "logistic_regression":
        return make_pipeline(StandardScaler(), LogisticRegression(**params))
    return HistGradientBoostingClassifier(**params)


def _independent(cfg, senses: list[str]) -> dict[str, dict[str, float]]:
    """The references recomputed here from the run's DataModule: its rows, the cache's
    vector features as they are, scikit-learn fitted directly."""
    dm = build_datamodule(cfg.data, load=senses)
    dm.setup("fit")
    settings = ReferenceSettings.of(dict(cfg.reference))
    x = np.concatenate([np.asarray(dm.arrays[s], np.float64) for s in sorted(senses)], 1)
    tr, va = dm.train_rows, dm.val_rows
    y = dm.labels
    out = {}
    with threadpool_limits(limits=1):
        for name in LEARNERS:
            params = hyperparameters(name, False, settings.settings)
            probs = _sklearn(name, params).fit(x[tr], y[tr]).predict_proba(x[va])
            scores = _by_hand(probs, y[va])
            pred = probs.argmax(1)
            rights = [
                lift_verdicts(pred[dm.recordings[va] == r], probs[dm.recordings[va] == r]).verdict
                == y[va][dm.recordings[va] == r][0]
                for r in np.unique(dm.recordings[va])
            ]
            out[name] = {**scores, "lift_accuracy": float(np.mean(rights))}
            # the lift level: each lift's mean and max, its class
            lifts = {
                side: [
                    (
                        pooled(x[rows][dm.recordings[rows] == r]),
                        y[rows][dm.recordings[rows] == r][0],
                    )
                    for r in np.unique(dm.recordings[rows])
                ]
                for side, rows in (("train", tr), ("val", va))
            }
            xl, yl = (np.array(v) for v in zip(*lifts["train"], strict=True))
            xv, yv = (np.array(v) for v in zip(*lifts["val"], strict=True))
            params = hyperparameters(name, True, settings.settings)
            probs = _sklearn(name, params).fit(xl, yl).predict_proba(xv)
            scores = _by_hand(probs, yv)
            out[f"{name}_lifts"] = {
                "lift_accuracy": scores["accuracy"],
                "nll": scores["nll"],
                "ece": scores["ece"],
            }
    return out


@pytest.fixture(scope="module")
def tactile_runs(tiny_cache_cfg, tmp_path_factory):
    """A tactile run (lifts held out), then a second strategy of the same seed, split and
    senses in the same store, then one with ``reference=none``: one training of the net."""
    root = tmp_path_factory.mktemp("references")
    store = root / "store"
    first = train_config(tiny_cache_cfg, store, "tactile", ["threads=1", *WITH_REFERENCES])
    a = run(first, root / "a")
    (stored,) = (store / "references").glob("*.json")
    mtime = stored.stat().st_mtime_ns
    records = []
    handler = logging.Handler(logging.INFO)
    handler.emit = records.append
    logger = logging.getLogger("fillsense.references")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        second = train_config(
            tiny_cache_cfg,
            store,
            "unimodal",
            ["modalities=[tactile]", "threads=1", *WITH_REFERENCES],
        )
        b = run(second, root / "b")
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    off = run(train_config(tiny_cache_cfg, store, "tactile", ["reference=none"]), root / "c")
    return {
        "cfg": first,
        "metrics": [a, b, off],
        "files": [json.loads((root / d / "metrics.json").read_text()) for d in "abc"],
        "stored": stored,
        "mtime": mtime,
        "log": [r.getMessage() for r in records],
        "root": root,
    }


@pytest.mark.slow
def test_a_run_has_references_equal_to_an_independent_fit(tactile_runs):
    ref = tactile_runs["files"][0]["reference"]
    assert ref["senses"] == ["tactile"] and ref["inputs"] == {"tactile": "as cached"}
    assert set(ref["learners"]) == {*LEARNERS, *LIFT_LEARNERS}
    assert len(ref["key"]) == 16 and tactile_runs["stored"].stem == ref["key"]
    # the fit's seconds are in the store's file (metrics.json: the same for the same config)
    assert ref["fit_seconds"] is None
    assert json.loads(tactile_runs["stored"].read_text())["fit_seconds"] > 0
    for name in LEARNERS:
        got = ref["learners"][name]
        assert set(got) == {
            "accuracy",
            "per_class_accuracy",
            "nll",
            "ece",
            "lift_accuracy",
            "n_val",
        }
        assert got["n_val"] == tactile_runs["files"][0]["n_val"]
        assert list(got["per_class_accuracy"]) == tactile_runs["files"][0]["class_names"]
    for name in LIFT_LEARNERS:
        got = ref["learners"][name]
        assert set(got) == {"lift_accuracy", "nll", "ece", "n_lifts"}
        assert got["n_lifts"] == tactile_runs["files"][0]["n_lifts"]
    expected = _independent(tactile_runs["cfg"], ["tactile"])
    for name, values in expected.items():
        for key, value in values.items():
            assert ref["learners"][name][key] == pytest.approx(value, abs=1e-12), (name, key)
    # TensorBoard: each learner's accuracy (the lift level's lift accuracy) and the hparams'
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tactile_runs["root"] / "a"), size_guidance={"images": 0})
    events.Reload()
    for name in LEARNERS:
        want = ref["learners"][name]
        assert events.Scalars(f"reference/{name}/accuracy")[-1].value == pytest.approx(
            want["accuracy"]
        )
        assert events.Scalars(f"reference/{name}/lift_accuracy")[-1].value == pytest.approx(
            want["lift_accuracy"]
        )
        assert events.Scalars(f"hp/reference_{name}_accuracy")[0].value == pytest.approx(
            want["accuracy"]
        )
    lifted = ref["learners"]["gradient_boosting_lifts"]["lift_accuracy"]
    tag = "reference/gradient_boosting_lifts/lift_accuracy"
    assert events.Scalars(tag)[-1].value == pytest.approx(lifted)


@pytest.mark.slow
def test_a_second_strategy_of_the_seed_split_and_senses_reuses_the_references(tactile_runs):
    a, b, _ = tactile_runs["files"]
    assert b["strategy"] == "unimodal" and b["reference"] == a["reference"]
    assert tactile_runs["stored"].stat().st_mtime_ns == tactile_runs["mtime"]
    assert any("reused" in m for m in tactile_runs["log"]), tactile_runs["log"]
    assert not any("fitted" in m for m in tactile_runs["log"])
    assert len(list(tactile_runs["stored"].parent.glob("*.json"))) == 1


@pytest.mark.slow
def test_reference_none_gives_none_and_changes_no_figure(tactile_runs):
    a, _, off = tactile_runs["files"]
    assert "reference" in off and off["reference"] is None
    assert off["accuracy"] == a["accuracy"] and off["nll"] == a["nll"]
    # the config the report groups runs by is the same: one setting, pooled
    assert off["config"] == a["config"] and off["config_hash"] != a["config_hash"]


@pytest.mark.slow
def test_a_sample_split_run_has_no_lift_references(tiny_cache_cfg, tmp_path):
    cfg = train_config(
        tiny_cache_cfg,
        tmp_path / "store",
        "tactile",
        ["data.split.method=sample", *WITH_REFERENCES],
    )
    ref = run(cfg, tmp_path / "run")["reference"]
    assert set(ref["learners"]) == set(LEARNERS)
    assert all(v["lift_accuracy"] is None for v in ref["learners"].values())


def _planted(rng, lifts_per_class: int, samples: int, classes: int, separable: bool):
    """Lifts of ``samples`` samples each; a separable class's features are its one-hot code
    (times 5) plus unit noise, else noise alone."""
    y = np.repeat(np.arange(classes), lifts_per_class * samples)
    lift = np.array(
        [f"{c}-{i // samples}" for c in range(classes) for i in range(lifts_per_class * samples)]
    )
    stamp = np.tile(np.arange(samples), classes * lifts_per_class)
    x = rng.standard_normal((len(y), classes + 3))
    if separable:
        x[:, :classes] += 5 * np.eye(classes)[y]
    return Rows(x, y, lift, stamp)


def test_planted_features_reach_their_known_accuracy():
    """Features that separate the classes: every learner is right on every sample and lift;
    noise: about chance. A learner that ignored its inputs, or scored other rows, fails."""
    rng = np.random.default_rng(0)
    names = [f"c{i}" for i in range(4)]
    settings = ReferenceSettings.of({"learners": list(LEARNERS), "per_lift": True})
    train = _planted(rng, 6, 10, 4, separable=True)
    val = _planted(rng, 2, 10, 4, separable=True)
    with threadpool_limits(limits=1):
        got = score_learners(train, val, names, settings)
    for name in LEARNERS:
        assert got[name]["accuracy"] == 1.0 and got[name]["lift_accuracy"] == 1.0
        assert got[name]["per_class_accuracy"] == dict.fromkeys(names, 1.0)
        assert got[name]["nll"] < 0.2 and got[name]["n_val"] == 80
        assert got[f"{name}_lifts"]["lift_accuracy"] == 1.0
        assert got[f"{name}_lifts"]["n_lifts"] == 8
    noise = score_learners(
        _planted(rng, 6, 10, 4, False), _planted(rng, 2, 10, 4, False), names, settings
    )
    assert all(noise[n]["accuracy"] < 0.5 for n in LEARNERS)
    # a class without validation samples has no accuracy; without lifts, no lift learners
    keep = val.y != 3
    some = Rows(val.x[keep], val.y[keep])
    flat = score_learners(Rows(train.x, train.y), some, names, settings)
    assert set(flat) == set(LEARNERS)
    assert flat["logistic_regression"]["per_class_accuracy"]["c3"] is None
    assert flat["logistic_regression"]["lift_accuracy"] is None


def test_the_learners_hyperparameters_are_the_documented_ones():
    assert HYPERPARAMETERS["logistic_regression"] == {"C": 1.0, "max_iter": 2000}
    gb = hyperparameters("gradient_boosting")
    assert gb == {
        "learning_rate": 0.1,
        "max_iter": 200,
        "max_leaf_nodes": 31,
        "min_samples_leaf": 20,
        "l2_regularization": 0.0,
        "early_stopping": False,
        "random_state": 0,
    }
    assert hyperparameters("gradient_boosting", lifts=True)["min_samples_leaf"] == 3
    assert (
        hyperparameters("gradient_boosting", settings={"gradient_boosting": {"max_iter": 5}})[
            "max_iter"
        ]
        == 5
    )
    with pytest.raises(ValueError, match="no setting"):
        hyperparameters("logistic_regression", settings={"logistic_regression": {"tol": 1}})
    with pytest.raises(ValueError, match="not one of"):
        ReferenceSettings.of({"learners": ["random_forest"]})
    assert ReferenceSettings.of({"learners": []}) is None and ReferenceSettings.of(None) is None


def test_an_image_enters_as_a_grey_thumbnail():
    """8x8 grey thumbnails: the channels' mean, each pixel its block's mean, / 255; the senses
    by name whatever order the strategy lists them in."""
    image = np.zeros((1, 64, 64, 3), np.uint8)
    image[0, :, :32] = (255, 255, 0)  # left half: grey 170
    image[0, :8, 56:] = 255  # the top-right block white
    thumb = thumbnails(image, 8).reshape(8, 8)
    assert thumb[:, :4] == pytest.approx(np.full((8, 4), 170 / 255))
    assert thumb[0, 7] == pytest.approx(1.0) and thumb[1:, 4:] == pytest.approx(0.0)
    arrays = {"camera": image, "joints": np.array([[1.0, 2.0]], np.float32)}
    kinds = {"camera": "image", "joints": "vector"}.get
    x, inputs = sample_features(arrays, ["joints", "camera"], kinds, np.array([0]), 8)
    assert x.shape == (1, 66) and x.dtype == np.float64
    assert x[0, :64] == pytest.approx(thumb.reshape(-1)) and list(x[0, 64:]) == [1.0, 2.0]
    assert inputs == {"camera": "8x8 grey thumbnail", "joints": "as cached"}

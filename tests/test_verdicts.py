"""One verdict rule per lift (``fillsense.verdicts``), through every entry point that gives
one: the report (from a predictions.csv as it reads it), ``predict()``, the live classifier
(``LiftClassifier.feed``) and the ROS 2 node (examples/ros2_node.py, under a stand-in
rclpy). Each is driven with the same scripted samples (a scripted model in place of the
trained one; the real bag, ingestion and plumbing around it) and must give the verdicts of
the table of cases below."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import train_config
from fillsense.verdicts import UNDECIDED, LiftTally, lift_verdicts, prediction_name

U, A, B, C = UNDECIDED, 0, 1, 2
NODE = Path(__file__).parents[1] / "examples" / "ros2_node.py"


def _probs(preds: list[int], conf: dict[int, float], classes: int) -> np.ndarray:
    """Each sample's probabilities: ``conf[pred]`` on its prediction, the rest shared out
    evenly (an undecided sample's: all even)."""
    out = np.full((len(preds), classes), 1.0 / classes)
    for i, p in enumerate(preds):
        if p != U:
            out[i] = (1 - conf[p]) / (classes - 1)
            out[i, p] = conf[p]
    return out


@dataclass(frozen=True)
class Case:
    """A lift's scripted samples for a lift of n samples (n >= 5), and the verdicts every
    entry point must give: class indices, None for undecided (``log_prob``: also where the
    strategy gives no probabilities; ``own``: a frame kind has none)."""

    name: str
    preds: object  # n -> the samples' predictions, in time order
    conf: dict | None  # the probability on each predicted class; None: no probabilities
    majority: int | None
    log_prob: int | None = None
    own: int | None = None
    sequential: bool = False

    def script(self, n: int, classes: int) -> tuple[np.ndarray, np.ndarray | None]:
        preds = list(self.preds(n))
        assert len(preds) == n
        probs = None if self.conf is None else _probs(preds, self.conf, classes)
        return np.array(preds), probs


def _tie(n: int) -> list[int]:
    """As many A as B, alternating from A (the first class seen); an odd n's first sample
    undecided."""
    return [U] * (n % 2) + [A, B] * (n // 2)


CASES = [
    Case("a clear majority", lambda n: [A] * (n - 1) + [B], {A: 0.7, B: 0.7}, A, log_prob=A),
    # the B frames are surer: their summed log-probability breaks the tie
    Case("a tie broken by log-probabilities", _tie, {A: 0.55, B: 0.9}, B, log_prob=B),
    Case("a tie without probabilities", _tie, None, None),
    # three undecided and two A: every sample that said something said A
    Case("undecided samples are no votes", lambda n: [U] * (n - 2) + [A, A], None, A),
    Case("all samples undecided", lambda n: [U] * n, None, None),
    Case(
        "a sequential kind's own verdict",
        lambda n: [A] * (n - 1) + [B],
        {A: 0.9, B: 0.9},
        A,
        log_prob=A,
        own=B,
        sequential=True,
    ),
]
IDS = [c.name for c in CASES]


def _want(case: Case) -> dict[str, int | None]:
    want = {"majority": case.majority}
    if case.conf is not None:
        want["log_prob"] = case.log_prob
    if case.sequential:
        want["own"] = case.own
    return want


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_rule_itself_and_its_running_form_agree(case):
    preds, probs = case.script(7, 3)
    v = lift_verdicts(preds, probs, case.sequential, num_classes=3)
    got = {"majority": v.majority, "log_prob": v.log_prob, "own": v.own}
    assert got == {"majority": case.majority, "log_prob": case.log_prob, "own": case.own}
    assert v.undecided == int((preds == U).sum()) and v.samples == 7
    tally = LiftTally(3, with_probs=probs is not None, sequential=case.sequential)
    for i in range(7):  # one sample at a time, as the live classifier adds them
        running = tally.add(preds[i], None if probs is None else probs[i : i + 1]).verdicts()
    assert running.majority == v.majority and running.own == v.own
    assert running.log_prob == v.log_prob and running.verdict == v.verdict
    if probs is not None:
        np.testing.assert_allclose(running.log_probs, v.log_probs, rtol=0, atol=1e-9)


# --- the entry points -------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tiny_cache_cfg, tiny_dataset, tmp_path_factory):
    """A tiny trained run (its data config, classes and ingestion are what the entry points
    read; its net is replaced by the script), one of its validation recordings and the
    dataset's boxes."""
    from fillsense.apps.train import run
    from fillsense.rundir.load import load_run

    d = tmp_path_factory.mktemp("verdicts")
    run(train_config(tiny_cache_cfg, d / "store", "proprio", ["~logger"]), d / "run")
    rec = json.loads((d / "run" / "split.json").read_text())["val_recordings"][0]
    return SimpleNamespace(
        dir=d / "run",
        run=load_run(d / "run"),
        recording=rec,
        bag=tiny_dataset / "recordings" / rec,
        boxes=tiny_dataset / "annotations.json",
    )


def _names_to_indices(got: dict[str, str | None], names: list[str]) -> dict[str, int | None]:
    return {r: None if c in (None, "undecided") else names.index(c) for r, c in got.items()}


def _report_verdicts(case: Case, names: list[str], tmp_path: Path) -> dict[str, int | None]:
    """The report's verdicts on a lift of the case's samples: the class whose lift, written
    with that class as its label in a run's predictions.csv (the columns a run writes, no
    ``prob_`` columns for a strategy without probabilities), the report counts right; None
    where it counts every label wrong."""
    from fillsense.reporting.lifts import anytime_accuracy, lift_accuracy
    from fillsense.reporting.runs import predictions

    preds, probs = case.script(7, len(names))
    right: dict[str, list[int]] = {}
    for label in range(len(names)):
        d = tmp_path / f"label{label}"
        d.mkdir()
        own = [f"prob_{c}" for c in names] if probs is not None else []
        with open(d / "predictions.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["index", "recording", "stamp_ns", "label", "pred", "confidence", *own])
            for i, p in enumerate(preds):
                row = [i, "lift", 10**18 + i * 10**8, names[label], prediction_name(p, names)]
                row.append("" if probs is None else f"{probs[i].max():.6f}")
                w.writerow(row + ([] if probs is None else [f"{x:.6f}" for x in probs[i]]))
        rows = predictions({"run_dir": str(d)})
        whole = anytime_accuracy(rows, horizons=(None,), sequential=case.sequential)
        assert whole["majority"][None] == lift_accuracy(rows)
        for rule, by_t in whole.items():
            if by_t[None] == 1.0:
                right.setdefault(rule, []).append(label)
            else:
                assert by_t[None] == 0.0
        right.update({rule: right.get(rule, []) for rule in whole})
    assert all(len(labels) <= 1 for labels in right.values()), right
    return {rule: labels[0] if labels else None for rule, labels in right.items()}


class _ScriptedModule:
    """A trained run's module that answers a batch with the case's scripted samples."""

    def __init__(self, case: Case, classes: int):
        self.case, self.classes = case, classes

    def evaluate(self, batch):
        n = len(next(iter(batch.values())))
        preds, probs = self.case.script(n, self.classes)
        shares = probs if probs is not None else np.full((n, self.classes), 1.0 / self.classes)
        return SimpleNamespace(pred=torch.from_numpy(preds), scores=torch.from_numpy(shares))


def _predict_verdicts(case: Case, trained) -> dict[str, int | None]:
    from fillsense.apps.predict import predict

    names = trained.run.class_names
    scripted = replace(
        trained.run,
        module=_ScriptedModule(case, len(names)),
        strategy=SimpleNamespace(
            sequential=case.sequential, scores_are_probabilities=case.conf is not None
        ),
    )
    (result,) = predict(scripted, [trained.bag], trained.boxes)
    assert result["samples"] >= 5
    got = {rule: v["class"] for rule, v in result["verdict"].items()}
    return _names_to_indices(got, names)


class _ScriptedModel:
    """``ExportedModel``'s interface (a frame kind's call, a sequential kind's step) giving
    the case's samples, one per call, for a lift of ``n`` samples."""

    def __init__(self, case: Case, classes: int, n: int):
        self.sequential, self.probabilities = case.sequential, case.conf is not None
        self.preds, probs = case.script(n, classes)
        self.scores = probs if probs is not None else np.full((n, classes), 1.0 / classes)
        self.i = 0

    def __call__(self, senses, present=None):
        i, self.i = self.i, self.i + 1
        return self.scores[i : i + 1], self.preds[i : i + 1]

    def initial_state(self, lifts=1):
        return []

    def step(self, senses, state, present=None):
        return (*self(senses, present), state)


def _lift_samples(trained) -> int:
    """How many samples the live classifier makes of the recording."""
    return len(_feed(_scripted_classifier(CASES[0], trained, 10**5), trained))


def _feed(clf, trained) -> list:
    """The recording's messages, one at a time in the bag's order, into ``clf.feed``."""
    from fillsense.bags.reader import Bag

    clf.reset(trained.recording)
    out = []
    for topic, t, _, msg in Bag(trained.bag).messages(
        clf.topics, time_base=clf.settings.time_base, lazy=list(clf.engine.cameras)
    ):
        out += clf.feed(topic, t, msg)
    return out + clf.finish()


def _scripted_classifier(case: Case, trained, n: int):
    from fillsense.deploy.stream import LiftClassifier

    base = LiftClassifier.from_run(trained.run, trained.boxes)
    model = _ScriptedModel(case, len(base.class_names), n)
    return LiftClassifier(model, base.settings, base.boxes, base.class_names)


def _stream_verdicts(case: Case, trained, n: int) -> dict[str, int | None]:
    verdicts = _feed(_scripted_classifier(case, trained, n), trained)
    assert len(verdicts) == n
    last = verdicts[-1]
    assert last.rule == ("own" if case.sequential else "majority")
    got = {last.rule: last.label}
    if case.conf is not None or last.log_prob is not None:  # none without probabilities
        got["log_prob"] = last.log_prob
    return _names_to_indices(got, trained.run.class_names)


def _node_verdicts(case: Case, trained, n: int, monkeypatch) -> dict[str, int | None]:
    """examples/ros2_node.py on the recording under a stand-in rclpy, its classifier's model
    the script: its last published verdict."""
    import runpy

    from fillsense.deploy.stream import LiftClassifier
    from ros2_stand_in import StandIn

    clf = _scripted_classifier(case, trained, n)  # the node makes it from the run's path
    types = LiftClassifier.from_run(trained.run, trained.boxes).message_types()
    with monkeypatch.context() as m:
        m.setattr(LiftClassifier, "from_run", classmethod(lambda cls, *args, **kwargs: clf))
        m.setattr(clf, "message_types", lambda: types)
        stand_in = StandIn(trained.bag).install(m)
        node = runpy.run_path(str(NODE))
        params = [f"model:={trained.dir}", "verdict_format:=json", "box_source:=annotations",
                  f"annotations:={trained.boxes}", f"recording:={trained.recording}"]  # fmt: skip
        node["main"](["ros2_node.py", "--ros-args", *(w for p in params for w in ("-p", p))])
    published = [msg.data for _, msg in stand_in.published]
    last = json.loads(published[-1])
    assert last["samples"] == n == len(published)
    got = {last["rule"]: last["verdict"]}
    if case.conf is not None or last["log_prob"] is not None:
        got["log_prob"] = last["log_prob"]
    return _names_to_indices(got, trained.run.class_names)


@pytest.mark.slow
def test_every_entry_point_gives_the_rules_verdicts(trained, tmp_path, monkeypatch):
    """The table of cases through the report, predict, the live classifier and the node:
    each gives the verdicts of the case (the majority, the summed log-probabilities' where
    there are probabilities, a sequential kind's own), so all agree."""
    names = trained.run.class_names
    assert len(names) >= 3
    n = _lift_samples(trained)
    assert n >= 5
    got, want = {}, {}
    for case in CASES:
        where = tmp_path / case.name.replace(" ", "_").replace("'", "")
        where.mkdir()
        # the stream and the node give the verdict by the lift's rule and the log-probability
        whole = _want(case)
        live = {k: v for k, v in whole.items() if k != ("majority" if case.sequential else "own")}
        want[case.name] = {"report": whole, "predict": whole, "stream": live, "node": live}
        got[case.name] = {
            "report": _report_verdicts(case, names, where),
            "predict": _predict_verdicts(case, trained),
            "stream": _stream_verdicts(case, trained, n),
            "node": _node_verdicts(case, trained, n, monkeypatch),
        }
    departs = [
        f"{case}: {point} gives {verdicts}, the rule {want[case][point]}"
        for case, by_point in got.items()
        for point, verdicts in by_point.items()
        if verdicts != want[case][point]
    ]
    assert not departs, "\n".join(departs)  # the whole table: who departs, on which case

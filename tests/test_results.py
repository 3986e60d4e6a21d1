"""Results that stay true after a change (issue #16): the paper's protocol is the paper's
method, a run directory holds its current config's result or none, resumes and stored nets
are of the same config and code, folds are stratified, absent classes are not 0 %."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import NO_REFERENCES, WITH_REFERENCES, run_cli, train_config
from fillsense.apps.train import run
from fillsense.reporting.paper import PAPER_CLASSES
from fillsense.reporting.runs import ReportError
from fillsense.rundir.scan import collect
from fillsense.strategies.config import strategy_of
from fillsense.strategies.kinds import Unimodal
from fillsense.utils.compose import compose_config


def test_the_paper_experiment_runs_the_papers_mid_fusion():
    """The paper trains its fusion net on the unimodal nets' own training outputs."""
    for experiment in ("paper", "leakfree"):
        cfg = compose_config("train", [f"experiment={experiment}", "strategy=mid_fusion"])
        assert cfg.stacking.method == "in_sample", experiment
    assert compose_config("train", ["strategy=mid_fusion"]).stacking.method == "cross_fit"
    # the other strategies of the paper sweep compose as before
    tactile = compose_config("train", ["experiment=paper", "strategy=tactile"]).strategy
    assert isinstance(strategy_of(tactile), Unimodal)


def test_cross_fit_folds_are_stratified_by_class():
    """Every fold holds out recordings (or samples) of every class that has enough of them,
    so no fold net misses a class."""
    from fillsense.data.splits import SPLITTERS, SplitTable
    from fillsense.ingest.data_config import SplitConfig

    n_classes, per_class, frames = 7, 3, 4
    recordings = np.repeat([f"r{i:02d}" for i in range(n_classes * per_class)], frames)
    labels = np.repeat(np.arange(n_classes).repeat(per_class), frames)
    rows = np.arange(len(labels))
    for method in ("recording", "sample"):
        table = SplitTable(labels, [str(c) for c in range(n_classes)], {"recording": recordings})
        splitter = SPLITTERS[method](table, SplitConfig(method, 0.2, None, None, 0))
        for seed in range(5):
            folds = splitter.folds(rows, 3, seed, "stacking.folds")
            assert np.array_equal(np.sort(np.concatenate(folds)), rows)
            for held_out in folds:
                assert set(labels[held_out]) == set(range(n_classes)), (method, seed)
                fit = np.setdiff1d(rows, held_out)
                assert set(labels[fit]) == set(range(n_classes))
                if method == "recording":  # whole lifts stay on one side
                    assert not set(recordings[held_out]) & set(recordings[fit])


def test_the_model_store_key_holds_the_code_and_format_version(
    tiny_cache_cfg, tmp_path, monkeypatch
):
    """A new fillsense version trains its nets again instead of reusing older ones."""
    import fillsense
    from fillsense.strategies import store

    cfg = train_config(tiny_cache_cfg, tmp_path / "store", "tactile")
    run(cfg, tmp_path / "a")
    materials = [json.loads(p.read_text()) for p in (tmp_path / "store").glob("*.json")]
    assert [(m["fillsense_version"], m["store_format"]) for m in materials] == [
        (fillsense.__version__, store.STORE_FORMAT)
    ]
    trained = []
    real = store.ModelStore.get_or_train

    def spy(self, key, material, net, train):
        out = real(self, key, material, net, train)
        trained.extend(self.trained)
        return out

    monkeypatch.setattr(store.ModelStore, "get_or_train", spy)
    run(cfg, tmp_path / "b")
    assert trained == []  # the same version reuses
    monkeypatch.setattr(fillsense, "__version__", "99.0.0")
    run(cfg, tmp_path / "c")
    assert len(trained) == 1  # another version trains its own
    monkeypatch.setattr(fillsense, "__version__", fillsense.__version__)
    monkeypatch.setattr(store, "STORE_FORMAT", store.STORE_FORMAT + 1)
    run(cfg, tmp_path / "d")
    assert len(trained) == 2  # so does another store format


def _train_cli(cfg: dict, run_dir: Path, *extra: str):
    return run_cli(
        "fillsense.train",
        f"data.dataset_dir={cfg['dataset_dir']}",
        f"data.cache_dir={cfg['cache_dir']}",
        f"store_dir={run_dir.parent / 'store'}",
        f"hydra.run.dir={run_dir}",
        "unimodal=paper",  # the tiny data is too small for an inner split by recording
        "unimodal.tactile.epochs=2",
        NO_REFERENCES,
        *extra,
    )


@pytest.mark.slow
def test_a_failed_rerun_of_another_config_leaves_no_old_result(tiny_cache_cfg, tmp_path):
    d = tmp_path / "run"
    # a finished run (trained in this process: the command line's part is the rerun's)
    run(train_config(tiny_cache_cfg, tmp_path / "store", "tactile"), d)
    assert (d / "metrics.json").exists() and list(d.glob("events.out.tfevents.*"))
    # the same directory, another config, which fails
    proc = _train_cli(tiny_cache_cfg, d, "strategy=tactile", "unimodal.tactile.batch_size=0")
    assert proc.returncode == 2 and "unimodal.tactile.batch_size" in proc.stderr
    assert not (d / "metrics.json").exists() and not (d / "predictions.csv").exists()
    assert not (d / "split.json").exists() and not list(d.glob("events.out.tfevents.*"))
    runs, failed = collect(tmp_path)
    assert runs == [] and [f["run_dir"] for f in failed] == ["run"]


def _final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "checkpoints" / "final.pt", weights_only=True)


@pytest.mark.slow
def test_a_killed_run_resumes_only_from_its_own_configs_checkpoint(tiny_cache_cfg, tmp_path):
    def cfg(lr: float):
        return train_config(
            tiny_cache_cfg,
            tmp_path / "store",
            "sensor_fusion",
            ["modalities=[tactile,proprio]", "strategy.epochs=3", f"strategy.optimizer.lr={lr}"],
        )

    killed = tmp_path / "killed"
    run(cfg(0.01), killed)
    assert (killed / "checkpoints" / "last.ckpt").exists()
    (killed / "metrics.json").unlink()  # as if killed after its last epoch's checkpoint
    run(cfg(0.001), killed)  # another learning rate in the same directory
    run(cfg(0.001), tmp_path / "fresh")
    a, b = _final_weights(killed), _final_weights(tmp_path / "fresh")
    # the same config trained twice: equal up to float rounding (1e-6, where a resume from
    # the other learning rate's checkpoint moves weights by ~1e-2)
    for k in b:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=f"{k}: another config's")
    # and a checkpoint of the same config is still resumed: the same result as uninterrupted
    (killed / "metrics.json").unlink()
    ckpt = torch.load(killed / "checkpoints" / "last.ckpt", weights_only=True)
    assert (
        ckpt["fillsense"]["config_hash"]
        == json.loads((tmp_path / "fresh" / "metrics.json").read_text())["config_hash"]
    )
    run(cfg(0.001), killed)
    a = _final_weights(killed)
    for k in b:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)


def test_a_class_absent_from_validation_is_not_zero_percent(caplog):
    from fillsense.strategies.metrics import FillMetrics

    names = ["a", "b", "c"]
    cb = FillMetrics(names, can_abstain=False, scores_are_probabilities=True)
    label = torch.tensor([0, 0, 1, 1])  # no "c" in the validation split
    pred = torch.tensor([0, 1, 1, 1])
    probs = torch.nn.functional.one_hot(pred, 3).float()
    cb.records = [
        {
            "pred": pred,
            "probs": probs,
            "label": label,
            "index": torch.arange(4),
            "modality_probs": {},
        }
    ]
    module = SimpleNamespace(log=lambda *a, **k: None, trainer=SimpleNamespace(world_size=1))
    with caplog.at_level("WARNING"):
        cb.on_validation_epoch_end(SimpleNamespace(logger=None), module)
    per = cb.result["per_class_accuracy"]
    assert per["a"] == 0.5 and per["b"] == 1.0 and per["c"] is None
    assert "no validation sample of class c" in caplog.text


# the paper's seven classes (the report puts its Table 1 beside runs of these only)
NAMES = list(PAPER_CLASSES)
A, B = NAMES[:2]


def _fake_run(
    sweep: Path,
    name: str,
    strategy: str,
    seed: int,
    acc: float,
    split: str = "sample",
    lifts: dict[str, tuple[str, list[str]]] | None = None,
    per_class: dict | None = None,
    senses: list[str] | None = None,
    **config,
) -> Path:
    """A run directory as train writes it: metrics.json with its flat config, .hydra/, and
    predictions.csv (``lifts``: recording -> (true class, predicted classes)); ``senses``
    its modalities (tactile's, else all three, by default)."""
    d = sweep / name
    (d / ".hydra").mkdir(parents=True)
    mods = senses or (["tactile"] if strategy == "tactile" else ["proprio", "tactile", "vision"])
    method, _, group = split.partition("=")  # a split's name (group=<column>), as train's
    flat = {
        "seed": seed,
        "data.seed": seed,
        "data.split.method": method,
        "data.split.group": group or None,
        "data.preprocess.image_size": 64,
        "strategy.name": strategy,
        **config,
    }
    (d / "metrics.json").write_text(
        json.dumps(
            {
                "strategy": strategy,
                "modalities": mods,
                "seed": seed,
                "split": split,
                "config": flat,
                "class_names": NAMES,
                "n_val": 10,
                "accuracy": acc,
                "per_class_accuracy": dict.fromkeys(NAMES, acc) | (per_class or {}),
                "confusion_matrix": (5 * np.eye(len(NAMES), dtype=int)).tolist(),
                "undecided_rate": None,
            }
        )
    )
    rows = ["index,recording,stamp_ns,label,pred"]
    for rec, (label, preds) in (lifts or {}).items():
        rows += [f"{i},{rec},{i},{label},{p}" for i, p in enumerate(preds)]
    (d / "predictions.csv").write_text("\n".join(rows) + "\n")
    return d


def test_report_groups_by_what_differs_and_shows_both_protocols(tmp_path):
    from fillsense.reporting.sweep import report

    sweep = tmp_path / "sweep"
    lifts = {  # majority right, majority wrong, a tie (wrong)
        0: {"r1": (A, [A, A, B]), "r2": (B, [A, A, B]), "r3": (B, [A, B])},
        1: {"r1": (A, [A]), "r2": (B, [B, B]), "r3": (B, [B, A, B])},
    }
    for seed, (s_acc, r_acc) in enumerate([(0.9, 0.5), (0.8, 0.3)]):
        _fake_run(sweep, f"t_sample_{seed}", "tactile", seed, s_acc)
        _fake_run(sweep, f"t_rec_{seed}", "tactile", seed, r_acc, "recording", lifts[seed])
        for stacking, acc in (("in_sample", 0.95), ("cross_fit", 0.7)):
            _fake_run(
                sweep,
                f"mid_{stacking}_{seed}",
                "mid_fusion",
                seed,
                acc - 0.1 * seed,
                **{"strategy.stacking": stacking},
            )
    # the same tactile config and seed again: counted once, and said so
    _fake_run(sweep, "t_sample_0_again", "tactile", 0, 0.1)
    # a run killed without a marker, and a failed one
    (sweep / "killed" / ".hydra").mkdir(parents=True)
    (sweep / "failed" / ".hydra").mkdir(parents=True)
    (sweep / "failed" / "FAILED.txt").write_text("Traceback\nRuntimeError: boom\n")
    # a class without a validation sample in one run: left out of its mean
    _fake_run(
        sweep,
        "t_img128",
        "tactile",
        0,
        0.6,
        per_class={A: 0.6, B: None},
        **{"data.preprocess.image_size": 128},
    )
    _fake_run(
        sweep,
        "t_img128_1",
        "tactile",
        1,
        0.4,
        per_class={A: 0.4, B: 0.2},
        **{"data.preprocess.image_size": 128},
    )

    text = report(sweep, plots=False)
    md = (sweep / "report.md").read_text()
    assert "`data.preprocess.image_size`" in md and "`strategy.stacking`" in md
    assert "`data.seed`" in md  # said to follow the seed, not a variant of its own
    assert "data.seed=" not in text
    assert "paper protocol (split=sample)" in text and "lifts held out (split=recording)" in text
    with open(sweep / "table.csv") as f:
        table = list(__import__("csv").DictReader(f))
    key = {(r["strategy"], r["variant"], r["split"]): r for r in table}
    tac = "data.preprocess.image_size=64"
    assert set(key) == {
        ("tactile", tac, "sample"),
        ("tactile", tac, "recording"),
        ("tactile", "data.preprocess.image_size=128", "sample"),
        ("mid_fusion", "strategy.stacking=in_sample", "sample"),
        ("mid_fusion", "strategy.stacking=cross_fit", "sample"),
    }
    sample = key[("tactile", tac, "sample")]
    assert float(sample["mean_accuracy"]) == pytest.approx(85.0)  # 0.1 of the duplicate not in
    assert sample["n_runs"] == "2" and sample["seeds"] == "0 1"
    assert "t_sample_0_again" in md and "counted once" in md
    rec = key[("tactile", tac, "recording")]
    assert float(rec["mean_accuracy"]) == pytest.approx(40.0)
    # per lift: seed 0 gets 1 of 3 lifts (r2 wrong, r3 a tie), seed 1 gets 3 of 3
    assert float(rec["per_lift_mean"]) == pytest.approx(100 * (1 / 3 + 1) / 2, abs=0.01)
    assert rec["paper_mean"] == "74.9" and sample["paper_mean"] == "74.9"
    # the paper's mid fusion is in-sample stacking: cross_fit gets no paper number beside it
    assert key[("mid_fusion", "strategy.stacking=in_sample", "sample")]["paper_mean"] == "90.6"
    assert key[("mid_fusion", "strategy.stacking=cross_fit", "sample")]["paper_mean"] == ""
    # the headline: both protocols side by side with the leakage gap (85 - 40)
    line = next(ln for ln in text.splitlines() if ln.startswith("tactile") and tac in ln)
    assert "85.0 ± 7.1 (2)" in line and "40.0 ± 14.1 (2)" in line and "+45.0" in line
    assert "66.7 ± 47.1" in line and "74.9 ± 2.2" in line
    # missing and failed runs are listed
    assert "MISSING killed" in text and "FAILED failed: RuntimeError: boom" in text
    assert "- `killed`" in md
    with open(sweep / "per_class.csv") as f:
        per = {(r["variant"], r["split"]): r for r in __import__("csv").DictReader(f)}
    assert float(per[("data.preprocess.image_size=128", "sample")][B]) == pytest.approx(20.0)
    assert f"no validation sample of {B} in 1 of 2 runs" in md


def test_report_of_one_protocol_says_which(tmp_path):
    from fillsense.reporting.sweep import report

    for seed in (0, 1):
        _fake_run(tmp_path, f"r{seed}", "tactile", seed, 0.5, "recording", {"r1": (A, [A])})
    text = report(tmp_path, plots=True)
    assert (
        "lifts held out (split=recording)" in text
        and "paper protocol" not in text.split("\n\n")[1].splitlines()[0]
    )
    assert "nothing else differs" in text
    assert (tmp_path / "confusion_tactile.png").stat().st_size > 1000


def test_a_report_pools_another_sweeps_runs_beside_its_own(tmp_path):
    """experiment=unseen's containers held out beside make demo's two protocols: one
    headline, three protocols, the gaps between them; the other sweep's runs named by path."""
    from fillsense.reporting.sweep import report

    demo, unseen = tmp_path / "demo", tmp_path / "unseen"
    lift = {"r1": (A, [A])}
    for seed in (0, 1):
        _fake_run(demo, f"s{seed}", "tactile", seed, 0.8, experiment_name="demo")
        _fake_run(demo, f"r{seed}", "tactile", seed, 0.6, "recording", lift, experiment_name="demo")
        for fold in range(3):
            d = _fake_run(
                unseen,
                f"g{seed}_{fold}",
                "tactile",
                seed,
                0.3 + 0.1 * fold + 0.1 * seed,
                "group=instance",
                lift,
                experiment_name="unseen",
                **{"data.split.group": "instance", "data.split.folds": 3, "data.split.fold": fold},
            )
            m = json.loads((d / "metrics.json").read_text())
            m.update(folds=3, fold=fold, lifts_held_out=True)
            (d / "metrics.json").write_text(json.dumps(m))
    (demo / "failed" / ".hydra").mkdir(parents=True)
    (demo / "failed" / "FAILED.txt").write_text("RuntimeError: boom\n")

    text = report(unseen, plots=False, pooled=[demo])
    header, line = (ln for ln in text.splitlines() if ln.startswith(("strategy", "tactile")))
    assert "variant" not in header  # the experiments' names change no result
    for column in (
        "paper protocol (split=sample)",
        "lifts held out (split=recording)",
        "whole instances held out (split=group, group=instance), 3 folds",
        "leakage gap (sample - recording)",
        "unseen gap (recording - group=instance, 3 folds)",
    ):
        assert column in header
    assert "80.0 ± 0.0 (2)" in line and "60.0 ± 0.0 (2)" in line
    # each seed's mean over its folds (40, 50), then over seeds: not the 6 runs' 45.0 ± 10.5
    assert "45.0 ± 7.1 (2 seeds x 3 folds)" in line and "+15.0" in line
    md = (unseen / "report.md").read_text()
    assert md.startswith("# Sweep report: unseen + demo (runs pooled)")
    assert "- `../demo/failed`: RuntimeError: boom" in md
    assert "## Per fold" in md and not (demo / "report.md").exists()
    assert "## Anytime" in md  # the lifts held out, whole: one verdict per lift
    with pytest.raises(ReportError, match="nowhere: no such sweep directory"):
        report(unseen, plots=False, pooled=[tmp_path / "nowhere"])


def _write_predictions(d: Path, lifts: dict[str, tuple[str, str, list[float]]]) -> None:
    """predictions.csv: recording -> (true class, predicted class, its frames' seconds)."""
    rows = ["index,recording,stamp_ns,label,pred"]
    for rec, (label, pred, seconds) in lifts.items():
        rows += [f"{len(rows)},{rec},{10**18 + int(t * 1e9)},{label},{pred}" for t in seconds]
    (d / "predictions.csv").write_text("\n".join(rows) + "\n")


def test_folds_pool_by_seed_with_units_fold_groups_sample_counts_and_the_matched_gap(tmp_path):
    """Instances held out by 3 folds beside 3 recording folds (the same training size) and the
    recording holdout: each seed's mean over its folds, then over seeds; the bootstrap's units
    (6 instances, 12 and 4 recordings); the groups each fold holds out; each anytime horizon's
    mean samples seen; the unseen gap at matched size beside the other; a sequential kind's
    rows named as its running verdicts."""
    import csv

    from fillsense.reporting.sweep import report

    sweep = tmp_path / "sweep"
    frames = [0.0, 0.3, 0.8, 1.5, 3.0]  # 2 samples by 0.5 s, 3 by 1 s, 4 by 2 s, 5 by 4 s
    # fold f holds out instances i<f>a and i<f>b, two lifts each: a's both right, b's r0 only
    instances = {f: [f"i{f}a", f"i{f}b"] for f in range(3)}

    def held(f: int) -> dict[str, tuple[str, str, list[float]]]:
        out = {}
        for inst in instances[f]:
            for lift in (0, 1):
                right = inst.endswith("a") or lift == 0
                out[f"{inst}_r{lift}"] = (A, A if right else B, frames)
        return out

    def folded(d: Path, fold: int, split: dict) -> None:
        m = json.loads((d / "metrics.json").read_text())
        m.update(folds=3, fold=fold, lifts_held_out=True)
        (d / "metrics.json").write_text(json.dumps(m))
        (d / "split.json").write_text(json.dumps(split))

    group = {"data.split.group": "instance", "data.split.folds": 3}
    by_fold = {0: [0.5, 0.6, 0.7], 1: [0.6, 0.8, 1.0]}  # seed -> each fold's accuracy
    for seed, accs in by_fold.items():
        for fold, acc in enumerate(accs):
            d = _fake_run(
                sweep, f"g{seed}{fold}", "tactile", seed, acc, "group=instance",
                **group, **{"data.split.fold": fold},
            )  # fmt: skip
            lifts = held(fold)
            _write_predictions(d, lifts)
            groups = {rec: rec.split("_")[0] for rec in lifts}
            split = {"group": "instance", "val_recordings": sorted(lifts), "val_groups": groups}
            folded(d, fold, split)
            # k recording folds over the same lifts: the matched training size
            d = _fake_run(
                sweep, f"r{seed}{fold}", "tactile", seed, 0.85, "recording",
                **{"data.split.folds": 3, "data.split.fold": fold},
            )  # fmt: skip
            _write_predictions(d, lifts)
            folded(d, fold, {"val_recordings": sorted(lifts)})
        # the recording holdout: 4 lifts of 6 frames
        d = _fake_run(sweep, f"h{seed}", "tactile", seed, [0.95, 0.85][seed], "recording")
        _write_predictions(d, {f"h{i}": (A, A, [*frames, 5.0]) for i in range(4)})
        # a sequential kind under the holdout: its rows are its running verdicts
        d = _fake_run(sweep, f"t{seed}", "temporal", seed, 0.9, "recording")
        _write_predictions(d, {f"h{i}": (A, A, [*frames, 5.0]) for i in range(4)})
        m = json.loads((d / "metrics.json").read_text())
        (d / "metrics.json").write_text(json.dumps(m | {"sequential": True}))

    text = report(sweep, plots=True)
    md = (sweep / "report.md").read_text()
    header, *lines = (ln for ln in text.splitlines() if ln.startswith(("strategy", "tactile")))
    line = lines[0]
    assert "lifts held out (split=recording), 3 folds" in header  # not the holdout's name
    assert "unseen gap (recording - group=instance, 3 folds)" in header
    assert "unseen gap, matched size (recording, 3 folds - group=instance, 3 folds)" in header
    # instances: seed means 60 and 80 (the 6 runs pooled as independent: 70.0 ± 17.9)
    assert "70.0 ± 14.1 (2 seeds x 3 folds) [95% CI " in line and "n=6 instances]" in line
    assert "85.0 ± 0.0 (2 seeds x 3 folds) [95% CI " in line and "n=12 recordings]" in line
    assert "90.0 ± 7.1 (2) [95% CI 100.0-100.0, n=4 recordings]" in line
    assert "+20.0" in line and "+15.0" in line  # 90 - 70 and, matched, 85 - 70
    with open(sweep / "table.csv") as f:
        table = {(r["strategy"], r["split"]): r for r in csv.DictReader(f)}
    inst = table[("tactile", "group=instance, 3 folds")]
    assert (inst["mean_accuracy"], inst["std_accuracy"], inst["n_runs"]) == ("70.00", "14.14", "6")
    assert (inst["n_seeds"], inst["folds"], inst["unit"], inst["n_units"]) == (
        "2",
        "3",
        "instance",
        "6",
    )
    # each instance's accuracy over its seeds: the a's 1.0, the b's 0.5; their mean 75 inside
    assert 50 <= float(inst["ci_low"]) < 75 < float(inst["ci_high"]) <= 100
    assert float(inst["per_lift_mean"]) == pytest.approx(75.0)
    assert 50 <= float(inst["per_lift_ci_low"]) < 75 < float(inst["per_lift_ci_high"]) <= 100
    assert table[("tactile", "recording")]["n_units"] == "4"
    assert table[("tactile", "recording, 3 folds")]["unit"] == "recording"
    # the per-fold table: each fold's accuracy over seeds, and the groups it holds out
    assert (
        "| tactile, split=group=instance, 3 folds | 55.0 ± 7.1 | 70.0 ± 14.1 | 85.0 ± 21.2 |" in md
    )
    assert "Held out by each fold of whole instances held out (split=group, group=instance)" in md
    assert "| 0 | i0a, i0b |" in md and "| 2 | i2a, i2b |" in md
    assert "| 1 | i1a_r0, i1a_r1, i1b_r0, i1b_r1 |" in md  # the recording folds' lifts
    assert " | " not in md.split("| 0 | ", 1)[1].splitlines()[0].strip(" |")  # one set a fold
    # the anytime table: each horizon's mean samples seen (the holdout's lifts have 6)
    anytime = md.split("## Anytime", 1)[1]
    assert "| 0.5 s (2.0 samples) | 1 s (3.0 samples) | 2 s (4.0 samples) |" in anytime
    assert "4 s (5.0 samples) | whole lift (5.0-6.0 samples) |" in anytime
    assert "| temporal, split=recording | majority of its running verdicts |" in anytime
    assert "| temporal, split=recording | its own (read the lift so far) |" in anytime
    assert "| tactile, split=recording | majority of frames |" in anytime
    assert (sweep / "anytime.png").stat().st_size > 1000


def test_the_bootstrap_is_over_units_with_a_fixed_seed():
    from fillsense.reporting.units import bootstrap

    assert bootstrap(np.full(9, 0.75)) == (75.0, 75.0)  # one value: no spread
    ci = bootstrap(np.array([1.0, 0.0]))  # two units: a resample is 0, 0.5 or 1
    assert ci == bootstrap(np.array([1.0, 0.0])) and ci[0] <= 25 and ci[1] >= 75


def _with_references(d: Path, learners: dict[str, dict] | None) -> None:
    """A run's metrics.json with ``reference`` as train writes it: ``learners`` (None:
    ``reference: null``, reference=none)."""
    m = json.loads((d / "metrics.json").read_text())
    m["reference"] = None
    if learners is not None:
        m["reference"] = {
            "senses": m["modalities"],
            "inputs": dict.fromkeys(m["modalities"], "as cached"),
            "key": "0123456789abcdef",
            "fit_seconds": 0.1,
            "learners": learners,
        }
    (d / "metrics.json").write_text(json.dumps(m))


def _sample_learner(acc: float, lift: float | None = None) -> dict:
    return {
        "accuracy": acc,
        "per_class_accuracy": dict.fromkeys(NAMES, acc),
        "nll": 1.0,
        "ece": 0.1,
        "lift_accuracy": lift,
        "n_val": 10,
    }


def _lift_learner(lift: float) -> dict:
    return {"lift_accuracy": lift, "nll": 1.0, "ece": 0.1, "n_lifts": 2}


def test_the_report_puts_the_best_reference_beside_each_row_and_flags_by_the_paired_se(
    tmp_path,
):
    """Each row's best reference is the learner of the highest mean accuracy over its runs
    (not the one that wins most seeds); the paired difference over seeds, its mean and SE
    (std / sqrt(n)) as computed by hand; a strategy 2 SEs below is flagged, one within 2 SEs
    is not; per lift, the lift-level and the sample-level learners' verdicts compete; runs
    with ``reference: null`` give empty columns and no column in report.md."""
    import csv

    from fillsense.reporting.sweep import report

    sweep = tmp_path / "sweep"
    right, half = {"r1": (A, [A]), "r2": (B, [B])}, {"r1": (A, [A]), "r2": (B, [A])}
    # tactile: 60, 62, 58 %; its per-lift 1, 0.5, 1
    # logistic regression 70, 71, 69 (mean 70, wins 2 of 3 seeds); gradient boosting 65, 80,
    # 66 (mean 70.33): the best; paired differences -5, -18, -8
    lr, gb = [0.70, 0.71, 0.69], [0.65, 0.80, 0.66]
    # per lift: logistic regression by samples 0.5, gradient boosting by samples 1, .5, .5;
    # on lifts: logistic regression 1, 1, 1 (the best, 100), gradient boosting .5, .5, 1
    for seed, (acc, lifts) in enumerate([(0.60, right), (0.62, half), (0.58, right)]):
        d = _fake_run(sweep, f"t{seed}", "tactile", seed, acc, "recording", lifts)
        _with_references(
            d,
            {
                "logistic_regression": _sample_learner(lr[seed], 0.5),
                "gradient_boosting": _sample_learner(gb[seed], [1.0, 0.5, 0.5][seed]),
                "logistic_regression_lifts": _lift_learner(1.0),
                "gradient_boosting_lifts": _lift_learner([0.5, 0.5, 1.0][seed]),
            },
        )
    # sensor fusion: 70, 60, 75 % against logistic regression's 65, 66, 67 (the best; gradient
    # boosting 60): +5, -6, +8, within 2 SEs
    for seed, acc in enumerate([0.70, 0.60, 0.75]):
        d = _fake_run(sweep, f"s{seed}", "sensor_fusion", seed, acc, "recording", right)
        _with_references(
            d,
            {
                "logistic_regression": _sample_learner([0.65, 0.66, 0.67][seed], 0.5),
                "gradient_boosting": _sample_learner(0.60, 0.5),
            },
        )
    # runs without references (older runs, reference=none) beside them: empty columns
    for seed in (0, 1):
        d = _fake_run(sweep, f"v{seed}", "vision", seed, 0.5, "recording", right)
        _with_references(d, None)

    text = report(sweep, plots=False)
    md = (sweep / "report.md").read_text()
    with open(sweep / "table.csv") as f:
        reader = csv.DictReader(f)
        columns = reader.fieldnames
        table = {r["strategy"]: r for r in reader}
    # the new columns come after every older one
    assert columns.index("per_lift_ci_high") < columns.index("best_reference")
    t = table["tactile"]
    assert t["best_reference"] == "gradient_boosting"
    assert float(t["best_reference_accuracy"]) == pytest.approx(211 / 3, abs=0.005)
    diffs = np.array([-5.0, -18.0, -8.0])
    se = np.sqrt(((diffs - diffs.mean()) ** 2).sum() / 2) / np.sqrt(3)
    assert float(t["vs_reference"]) == pytest.approx(-31 / 3, abs=0.005)
    assert float(t["vs_reference_se"]) == pytest.approx(se, abs=0.005)  # 3.93: -10.3 + 7.9 < 0
    assert t["vs_reference_flag"] == "below" and t["reference_n_seeds"] == "3"
    # per lift: tactile's 1, 0.5, 1 less logistic regression on lifts' 1, 1, 1: 0, -50, 0
    assert t["per_lift_best_reference"] == "logistic_regression_lifts"
    assert float(t["per_lift_best_reference_accuracy"]) == pytest.approx(100.0)
    assert float(t["per_lift_vs_reference"]) == pytest.approx(-50 / 3, abs=0.005)
    assert float(t["per_lift_vs_reference_se"]) == pytest.approx(50 / 3, abs=0.005)
    assert t["per_lift_vs_reference_flag"] == "within"  # -16.7 + 33.3 > 0: not flagged
    s = table["sensor_fusion"]
    assert s["best_reference"] == "logistic_regression"
    assert float(s["best_reference_accuracy"]) == pytest.approx(66.0)
    diffs = np.array([5.0, -6.0, 8.0])
    se = np.sqrt(((diffs - diffs.mean()) ** 2).sum() / 2) / np.sqrt(3)
    assert float(s["vs_reference"]) == pytest.approx(7 / 3, abs=0.005)
    assert float(s["vs_reference_se"]) == pytest.approx(se, abs=0.005)
    assert s["vs_reference_flag"] == "within"
    # per lift: the sample-level learners' verdicts (0.5) are the best there is
    assert s["per_lift_best_reference"] == "gradient_boosting"  # tied: the first by name
    # 1 - 0.5 every seed: +50, SE 0, above
    assert (s["per_lift_vs_reference"], s["per_lift_vs_reference_se"]) == ("50.00", "0.00")
    assert s["per_lift_vs_reference_flag"] == "above"
    v = table["vision"]
    new = columns[columns.index("best_reference") :]
    assert all(v[c] == "" for c in new) and v["mean_accuracy"] == "50.00"
    # report.md: the cells beside each protocol, the rule under the table
    header = next(ln for ln in md.splitlines() if ln.startswith("| strategy"))
    assert "| lifts held out (split=recording) % | best reference (split=recording)" in header
    assert "best reference per lift (split=recording) % (Δ ± SE)" in header
    tactile = next(ln for ln in md.splitlines() if ln.startswith("| tactile"))
    assert "| gradient boosting 70.3 (Δ -10.3 ± 3.9 SE: below) |" in tactile
    assert "| logistic regression on lifts 100.0 (Δ -16.7 ± 16.7 SE: ≈) |" in tactile
    fusion = next(ln for ln in md.splitlines() if ln.startswith("| sensor_fusion"))
    assert "| logistic regression 66.0 (Δ +2.3 ± 4.3 SE: ≈) |" in fusion
    vision = next(ln for ln in md.splitlines() if ln.startswith("| vision"))
    assert vision.count("| - |") == 2
    assert "yardsticks, not strategies" in md and "docs/references.md" in md
    assert "**below** where Δ + 2 SE < 0" in md
    assert "gradient boosting 70.3 (Δ -10.3 ± 3.9 SE: below)" in text

    # a sweep of runs without references only: no reference column, no note, empty cells
    old = tmp_path / "old"
    for seed in (0, 1):
        _fake_run(old, f"t{seed}", "tactile", seed, 0.6, "recording", right)  # no key at all
        _with_references(_fake_run(old, f"s{seed}", "tactile", seed, 0.7), None)
    report(old, plots=False)
    md = (old / "report.md").read_text()
    assert "best reference" not in md and "yardsticks" not in md
    with open(old / "table.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and all(r[c] == "" for r in rows for c in new)


def test_the_paired_difference_pools_each_seeds_folds_first():
    """2 seeds x 2 folds: each seed's mean difference over its folds (-10, -20), then mean
    and SE over the seeds (-15, 5), not over the 4 runs (SE 8.7); one seed: no SE, no flag."""
    from fillsense.reporting.references import LIFT, SAMPLE, best_reference, flag, reference_cell

    def run(seed: int, fold: int, lr: float, gb: float) -> dict:
        learners = {"logistic_regression": {"accuracy": lr}, "gradient_boosting": {"accuracy": gb}}
        return {"seed": seed, "fold": fold, "reference": {"learners": learners}}

    runs = [run(0, 0, 0.5, 0.6), run(0, 1, 0.5, 0.8), run(1, 0, 0.5, 0.6), run(1, 1, 0.5, 1.0)]
    ref = best_reference(runs, [0.5, 0.7, 0.6, 0.6], SAMPLE)
    assert ref["learner"] == "gradient_boosting" and ref["accuracy"] == pytest.approx(75.0)
    assert ref["diff"] == pytest.approx(-15.0) and ref["se"] == pytest.approx(5.0)
    assert ref["flag"] == "below" and (ref["n_seeds"], ref["n_runs"]) == (2, 4)
    assert ref["by_learner"] == pytest.approx(
        {"gradient_boosting": 75.0, "logistic_regression": 50.0}
    )
    # a row of 3 seeds whose third has no references: its 2 seeds compared, and said so
    cell = reference_cell(ref, n_seeds=3)
    assert cell == "gradient boosting 75.0 (Δ -15.0 ± 5.0 SE: below, 2 of 3 seeds)"
    one = best_reference(runs[:2], [0.5, 0.7], SAMPLE)
    assert one["se"] is None and one["flag"] is None
    assert reference_cell(one, 1) == "gradient boosting 70.0 (Δ -10.0, 1 seed: no SE)"
    # no lift figures, no references, no strategy figure: nothing to compare
    assert best_reference(runs, [0.5] * 4, LIFT) is None
    assert best_reference([{"seed": 0, "reference": None}], [0.5], SAMPLE) is None
    assert best_reference(runs[:1], [None], SAMPLE) is None
    assert (flag(-2.1, 1.0), flag(-1.9, 1.0), flag(2.1, 1.0), flag(-1e-14, 0.0)) == (
        "below",
        "within",
        "above",
        "within",
    )


def _with_metrics(d: Path, **keys) -> Path:
    """A run's metrics.json with ``keys`` added (``lift_accuracy``, ``folds``, ``fold``)."""
    m = json.loads((d / "metrics.json").read_text())
    (d / "metrics.json").write_text(json.dumps(m | keys))
    return d


def _paired_csv(sweep: Path) -> dict[tuple, dict]:
    import csv

    with open(sweep / "paired.csv") as f:
        rows = list(csv.DictReader(f))
    return {(r["split"], r["strategy"], r["metric"], r["versus"]): r for r in rows}


def _se(diffs: list[float]) -> float:
    return float(np.std(diffs, ddof=1) / np.sqrt(len(diffs)))


def test_paired_differences_of_each_fusion_from_its_best_input_and_the_other_fusions(tmp_path):
    """3 seeds, lifts held out: the best input of a fusion of tactile and proprio is the
    unimodal row of the higher mean (tactile per sample though proprio wins 2 of 3 seeds;
    proprio per lift), never vision's (not fused); Δ and SE by hand, flagged above, ≈ and
    below at 2 SEs; the other fusion row of the same senses both ways; per lift only where
    the split holds lifts whole; the section after the main table."""
    from fillsense.reporting.sweep import report

    sweep, lift = tmp_path / "sweep", {"r1": (A, [A])}
    # (strategy, senses): each seed's accuracy and lift_accuracy
    runs = {
        ("unimodal", "tactile"): ([0.60, 0.95, 0.62], [0.5, 1.0, 0.5]),  # means 72.3, 66.7
        ("unimodal", "proprio"): ([0.70, 0.71, 0.69], [1.0, 1.0, 0.5]),  # means 70.0, 83.3
        ("unimodal", "vision"): ([0.99, 0.99, 0.99], [1.0, 1.0, 1.0]),  # not fused
        ("sensor_fusion", "proprio+tactile"): ([0.80, 0.97, 0.80], [1.0, 1.0, 1.0]),
        ("mid_fusion", "proprio+tactile"): ([0.65, 0.93, 0.62], [0.5, 0.5, 0.75]),
    }
    for (strategy, mods), (accs, lifts) in runs.items():
        for seed, (acc, by_lift) in enumerate(zip(accs, lifts, strict=True)):
            name = f"{strategy}_{mods}_{seed}"
            d = _fake_run(
                sweep, name, strategy, seed, acc, "recording", lift, senses=mods.split("+")
            )
            _with_metrics(d, lift_accuracy=by_lift)
    # the paper's protocol: tactile and sensor fusion equal on every seed (its lift_accuracy
    # is no per-lift figure: the split holds no lift whole)
    for seed in range(3):
        for strategy, mods in (
            ("unimodal", ["tactile"]),
            ("sensor_fusion", ["proprio", "tactile"]),
        ):
            d = _fake_run(sweep, f"{strategy}_s{seed}", strategy, seed, 0.9, senses=mods)
            _with_metrics(d, lift_accuracy=1.0)

    report(sweep, plots=False)
    got = _paired_csv(sweep)
    tac, pro = "unimodal (tactile)", "unimodal (proprio)"
    sf, mf = "sensor_fusion (proprio+tactile)", "mid_fusion (proprio+tactile)"
    expected = {
        # sensor fusion less tactile per sample: +20, +2, +18 (13.3 ± 5.7: above)
        ("sensor_fusion", "accuracy", tac): ("best_input", [20, 2, 18], "above"),
        # less mid fusion: +15, +4, +18 (12.3 ± 4.3: above)
        ("sensor_fusion", "accuracy", mf): ("fusion", [15, 4, 18], "above"),
        # per lift, less proprio (83.3 beats tactile's 66.7): 0, 0, +50 (16.7 ± 16.7: ≈)
        ("sensor_fusion", "lift_accuracy", pro): ("best_input", [0, 0, 50], "within"),
        ("sensor_fusion", "lift_accuracy", mf): ("fusion", [50, 50, 25], "above"),
        # mid fusion less tactile: +5, -2, 0 (1.0 ± 2.1: ≈)
        ("mid_fusion", "accuracy", tac): ("best_input", [5, -2, 0], "within"),
        # less sensor fusion: the other way round (-12.3 ± 4.3: below)
        ("mid_fusion", "accuracy", sf): ("fusion", [-15, -4, -18], "below"),
        ("mid_fusion", "lift_accuracy", pro): ("best_input", [-50, -50, 25], "within"),
        ("mid_fusion", "lift_accuracy", sf): ("fusion", [-50, -50, -25], "below"),
    }
    assert set(got) == {("recording", *k) for k in expected} | {
        ("sample", "sensor_fusion", "accuracy", tac)
    }
    for (strategy, metric, versus), (kind, diffs, flagged) in expected.items():
        r = got[("recording", strategy, metric, versus)]
        assert (r["modalities"], r["variant"], r["versus_kind"]) == ("proprio+tactile", "", kind)
        assert float(r["delta"]) == pytest.approx(np.mean(diffs), abs=0.005), (strategy, versus)
        assert float(r["se"]) == pytest.approx(_se(diffs), abs=0.005), (strategy, versus)
        assert (r["n_seeds"], r["flag"]) == ("3", flagged), (strategy, metric, versus)
    # hand values of the first: 40 / 3 and sqrt(584 / 18)
    first = got[("recording", "sensor_fusion", "accuracy", tac)]
    assert (first["delta"], first["se"]) == ("13.33", "5.70")
    same = got[("sample", "sensor_fusion", "accuracy", tac)]
    assert (same["delta"], same["se"], same["flag"], same["n_seeds"]) == (
        "0.00",
        "0.00",
        "within",
        "3",
    )
    md = (sweep / "report.md").read_text()
    section = md.index("## Paired differences between strategies")
    assert md.index("## Validation accuracy by protocol") < section
    assert section < md.index("## Accuracy per class")
    lines = [ln for ln in md[section:].splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| protocol | fusion | figure | versus | Δ ± SE (points) |")
    assert (
        f"| lifts held out (split=recording) | {sf} | per sample | {tac} (best input) "
        "| +13.3 ± 5.7 | 3 | above |"
    ) in lines
    assert f"| {mf} | per sample | {tac} (best input) | +1.0 ± 2.1 | 3 | ≈ |" in md
    assert f"| {mf} | per sample | {sf} | -12.3 ± 4.3 | 3 | below |" in md
    assert "**below** where Δ + 2 SE < 0" in md[section:] and "`paired.csv`" in md


def test_paired_differences_pool_each_seeds_folds_first_and_pair_only_shared_seeds(tmp_path):
    """2 folds of whole instances held out: each seed's mean over its folds on each side, then
    the difference (+10, +20: 15 ± 5, above; the 4 runs as draws would read 15 ± 9.6, within);
    the fusion's third seed, which its best input lacks, is left out of the pair; runs without
    ``lift_accuracy`` give no per-lift row."""
    from fillsense.reporting.sweep import report

    sweep, lift = tmp_path / "sweep", {"r1": (A, [A])}
    by_fold = {  # (strategy, senses): seed -> each fold's accuracy
        ("unimodal", "tactile"): {0: [0.5, 0.7], 1: [0.6, 0.6]},  # no seed 2; mean 60
        ("unimodal", "proprio"): {0: [0.4, 0.4], 1: [0.4, 0.4], 2: [0.4, 0.4]},  # mean 40
        ("sensor_fusion", "proprio+tactile"): {0: [0.8, 0.6], 1: [0.9, 0.7], 2: [0.1, 0.1]},
    }
    group = {"data.split.group": "instance", "data.split.folds": 2}
    for (strategy, mods), seeds in by_fold.items():
        for seed, accs in seeds.items():
            for fold, acc in enumerate(accs):
                d = _fake_run(
                    sweep, f"{strategy}_{mods}_{seed}_{fold}", strategy, seed, acc,
                    "group=instance", lift, senses=mods.split("+"),
                    **group, **{"data.split.fold": fold},
                )  # fmt: skip
                _with_metrics(d, folds=2, fold=fold, lifts_held_out=True)

    report(sweep, plots=False)
    got = _paired_csv(sweep)
    assert list(got) == [
        ("group=instance, 2 folds", "sensor_fusion", "accuracy", "unimodal (tactile)")
    ]
    r = next(iter(got.values()))
    assert (r["versus_kind"], r["delta"], r["se"], r["n_seeds"], r["flag"]) == (
        "best_input",
        "15.00",
        "5.00",
        "2",
        "above",
    )


def test_a_report_without_fusions_writes_an_empty_paired_table(tmp_path):
    from fillsense.reporting.paired import COLUMNS
    from fillsense.reporting.sweep import report

    for seed in (0, 1):
        _fake_run(tmp_path, f"t{seed}", "tactile", seed, 0.6, "recording", {"r1": (A, [A])})
    report(tmp_path, plots=False)
    assert (tmp_path / "paired.csv").read_text().splitlines() == [",".join(COLUMNS)]
    md = (tmp_path / "report.md").read_text()
    assert "## Paired differences between strategies" in md
    assert "none: no fusion row with a figure to compare" in md


def _timed_rows(lifts: dict[str, tuple[str, list[tuple[float, str, float]]]]) -> list[dict]:
    """predictions.csv rows: recording -> (true class, [(seconds into the lift, predicted
    class, its probability)]), the rest of the probability on the other class."""
    rows = []
    for rec, (label, frames) in lifts.items():
        for t, pred, p in frames:
            other = B if pred == A else A
            rows.append(
                {
                    "recording": rec,
                    "stamp_ns": str(10**18 + int(t * 1e9)),
                    "label": label,
                    "pred": pred,
                    "confidence": f"{p:.6f}",
                    f"prob_{pred}": f"{p:.6f}",
                    f"prob_{other}": f"{1 - p:.6f}",
                }
            )
    return rows


def test_anytime_accuracy_reads_only_each_lifts_first_seconds():
    from fillsense.reporting.lifts import anytime_accuracy

    rows = _timed_rows(
        {
            # wrong for its first second, right after: the majority ties at 2 s, broken by
            # the log-probabilities (right), which are right from 2 s on
            "r1": (A, [(0.0, B, 0.6), (0.4, B, 0.6), (1.5, A, 0.7), (2.0, A, 0.7), (3.0, A, 0.7)]),
            # one confident right frame outweighs two hesitant wrong ones in log-probability,
            # not in the majority
            "r2": (B, [(0.0, A, 0.55), (0.3, A, 0.55), (0.6, B, 0.99)]),
        }
    )
    got = anytime_accuracy(rows, horizons=(0.5, 1.0, 2.0, None))
    assert got["majority"] == {0.5: 0.0, 1.0: 0.0, 2.0: 0.5, None: 0.5}
    assert got["log_prob"] == {0.5: 0.0, 1.0: 0.5, 2.0: 1.0, None: 1.0}
    # a hard vote writes no probabilities: the majority only
    votes = [{k: v for k, v in r.items() if not k.startswith("prob_")} for r in rows]
    assert set(anytime_accuracy(votes)) == {"majority"}
    assert anytime_accuracy([]) is None


def _drawn_confusion(fig) -> tuple[list[str], np.ndarray]:
    """What a confusion figure shows: its columns' names and the shares it colours."""
    ax = fig.axes[0]
    return [t.get_text() for t in ax.get_xticklabels()], np.asarray(ax.images[0].get_array())


def test_a_confusion_figure_has_an_undecided_column_and_rows_over_all_samples():
    """A class with 50 right, 10 wrong and 40 undecided: 0.50 on the diagonal, its accuracy
    (not 50 / 60 = 0.83 over the decided samples), 0.40 undecided, the row summing to 1."""
    from matplotlib import pyplot as plt

    from fillsense.utils.plots import confusion_figure

    fig = confusion_figure(
        np.array([[50, 10], [5, 95]]), ["a", "b"], show="fraction", undecided=np.array([40, 0])
    )
    columns, shares = _drawn_confusion(fig)
    assert columns == ["a", "b", "undecided"] and shares.shape == (2, 3)
    assert shares[0].tolist() == pytest.approx([0.5, 0.1, 0.4])
    assert shares[1].tolist() == pytest.approx([0.05, 0.95, 0.0])
    assert "0.50" in [t.get_text() for t in fig.axes[0].texts]
    plt.close(fig)
    # a strategy that cannot abstain: no undecided column, rows over all its samples as before
    fig = confusion_figure(np.array([[50, 10], [5, 95]]), ["a", "b"], show="fraction")
    columns, shares = _drawn_confusion(fig)
    assert columns == ["a", "b"] and shares[0].tolist() == pytest.approx([50 / 60, 10 / 60])
    plt.close(fig)


def test_a_hard_votes_tensorboard_confusion_and_metrics_count_the_undecided(tmp_path):
    """The hard vote's validation: the confusion figure logged to TensorBoard has the
    undecided column, its diagonal the per-class accuracy; metrics.json counts the undecided
    samples of each true class."""
    from matplotlib import pyplot as plt

    from fillsense.strategies.metrics import FillMetrics
    from fillsense.strategies.voting import UNDECIDED

    label = torch.tensor([0] * 100 + [1] * 10)
    pred = torch.tensor([0] * 50 + [1] * 10 + [UNDECIDED] * 40 + [1] * 10)
    cb = FillMetrics(["a", "b"], can_abstain=True, scores_are_probabilities=False)
    cb.records = [
        {
            "pred": pred,
            "probs": torch.full((110, 2), 0.5),
            "label": label,
            "index": torch.arange(110),
            "modality_probs": {},
        }
    ]
    logged = []
    trainer = SimpleNamespace(
        logger=SimpleNamespace(
            experiment=SimpleNamespace(add_figure=lambda tag, fig, **k: logged.append(fig))
        ),
        state=SimpleNamespace(fn="validate"),
        global_step=0,
    )
    module = SimpleNamespace(log=lambda *a, **k: None, trainer=SimpleNamespace(world_size=1))
    cb.on_validation_epoch_end(trainer, module)
    (fig,) = logged
    columns, shares = _drawn_confusion(fig)
    assert columns == ["a", "b", "undecided"]
    assert shares[0].tolist() == pytest.approx([0.5, 0.1, 0.4])
    assert np.diag(shares).tolist() == pytest.approx(list(cb.result["per_class_accuracy"].values()))
    plt.close(fig)
    rows = [{"recording": "r", "stamp_ns": i, "label": "a"} for i in range(110)]
    metrics = cb.write(tmp_path, {"strategy": "hard_vote"}, rows)
    assert metrics["confusion_matrix"] == [[50, 10], [0, 10]]
    assert metrics["undecided_by_class"] == [40, 0]


def test_the_reports_hard_vote_confusion_has_an_undecided_column(tmp_path, monkeypatch):
    """The report sums the runs' confusion matrices and undecided counts: 50 right, 10 wrong,
    40 undecided over two runs shows 0.50 on the diagonal. Runs older than the per-class
    undecided counts get the decided samples only, and the title says so."""
    import fillsense.reporting.figures as figures_module
    from fillsense.reporting.sweep import report
    from fillsense.utils.plots import confusion_figure

    drawn = {}

    def keep(cm, class_names, title="", **kw):
        drawn[title.split(",")[0]] = fig = confusion_figure(cm, class_names, title, **kw)
        return fig

    monkeypatch.setattr(figures_module, "confusion_figure", keep)
    monkeypatch.setattr("matplotlib.pyplot.close", lambda fig: None)
    names = NAMES
    for seed, (right, wrong, und) in enumerate([(30, 5, 25), (20, 5, 15)]):
        for sweep, per_class in (("new", True), ("old", False)):
            d = _fake_run(tmp_path / sweep, f"hv{seed}", "hard_vote", seed, 0.5)
            m = json.loads((d / "metrics.json").read_text())
            cm = np.zeros((len(names), len(names)), int)
            cm[0, 0], cm[0, 1] = right, wrong
            m |= {"confusion_matrix": cm.tolist(), "undecided_rate": und / (right + wrong + und)}
            if per_class:
                m["undecided_by_class"] = [und] + [0] * (len(names) - 1)
            (d / "metrics.json").write_text(json.dumps(m))
    report(tmp_path / "new", plots=True)
    columns, shares = _drawn_confusion(drawn["hard_vote"])
    assert columns == [*names, "undecided"]
    assert shares[0, [0, 1, len(names)]].tolist() == pytest.approx([0.5, 0.1, 0.4])
    assert (tmp_path / "new" / "confusion_hard_vote.png").stat().st_size > 1000
    drawn.clear()
    report(tmp_path / "old", plots=True)
    fig = drawn["hard_vote"]
    columns, shares = _drawn_confusion(fig)
    assert columns == names and shares[0, 0] == pytest.approx(50 / 60)
    assert "undecided not counted per class" in fig.axes[0].get_title()


def test_a_split_is_read_from_its_fields_and_an_old_runs_from_its_name(tmp_path):
    """The report names a split by metrics.json's fields (its config's method and group, its
    folds), never by parsing the split's name; a run older than the config in metrics.json
    holds only the name (sample, recording, group=<column>), the one thing read from it."""
    from fillsense.reporting.protocols import protocol, unseen
    from fillsense.reporting.sweep import report
    from fillsense.rundir.scan import RunSplit, run_split

    config = {"data.split.method": "group", "data.split.group": "instance"}
    new = {"split": "group=instance", "folds": 3, "config": config}
    old = {"split": "group=instance", "folds": 3}
    assert run_split(new) == run_split(old) == RunSplit("group", "instance", 3)
    assert run_split({**new, "split": "recording"}) == RunSplit("group", "instance", 3)
    assert run_split({"split": "recording"}) == RunSplit("recording")
    assert RunSplit("group", "instance", 3).name == "group=instance, 3 folds"
    assert protocol(RunSplit("group", "instance", 3)) == (
        "whole instances held out (split=group, group=instance), 3 folds"
    )
    assert unseen(RunSplit("group", "instance")) and not unseen(RunSplit("group", "recording"))
    # a sweep of old runs reports as the same sweep of new ones
    lift, folds = {"r1": (A, [A])}, {"data.split.folds": 3, "data.split.fold": 0}
    for sweep in ("new", "old"):
        for seed in (0, 1):
            _fake_run(tmp_path / sweep, f"s{seed}", "tactile", seed, 0.8)
            _fake_run(tmp_path / sweep, f"r{seed}", "tactile", seed, 0.6, "recording", lift)
            _fake_run(
                tmp_path / sweep, f"g{seed}", "tactile", seed, 0.4, "group=instance", lift, **folds
            )
        for path in (tmp_path / sweep).glob("*/metrics.json"):
            m = json.loads(path.read_text())
            if path.parent.name.startswith("g"):
                m.update(folds=3, fold=0, lifts_held_out=True)
            if sweep == "old":
                del m["config"]
            path.write_text(json.dumps(m))
    texts = [report(tmp_path / sweep, plots=False) for sweep in ("new", "old")]
    assert texts[0] == texts[1]
    assert "whole instances held out (split=group, group=instance), 3 folds" in texts[0]
    assert "unseen gap (recording - group=instance, 3 folds)" in texts[0]


def test_per_class_png_is_a_heatmap_of_strategy_by_class_per_protocol(tmp_path):
    """Seven strategies under two protocols (14 groups, more than a palette tells apart): one
    heatmap per protocol, a row per strategy and a column per class, each cell coloured by
    and written with its mean accuracy, "n/a" where a class has no validation sample."""
    from matplotlib import pyplot as plt

    from fillsense.reporting.figures import per_class_figure
    from fillsense.reporting.groups import summarise
    from fillsense.reporting.paper import PAPER
    from fillsense.reporting.sweep import report

    strategies = list(PAPER)
    for i, strategy in enumerate(strategies):
        for k, split in enumerate(("sample", "recording")):
            per = {c: (10 * i + j + 50 * k) / 100 for j, c in enumerate(NAMES)}
            per[NAMES[-1]] = None if (i, k) == (2, 1) else per[NAMES[-1]]
            for seed in (0, 1):
                _fake_run(
                    tmp_path, f"{strategy}_{split}_{seed}", strategy, seed, 0.5, split, {}, per
                )
    report(tmp_path, plots=True)
    assert (tmp_path / "per_class.png").stat().st_size > 10000
    rows, _ = summarise(collect(tmp_path)[0])
    fig = per_class_figure(rows)
    heatmaps = [ax for ax in fig.axes if ax.images]
    assert len(heatmaps) == 2
    for k, (ax, split) in enumerate(zip(heatmaps, ("sample", "recording"), strict=True)):
        assert f"split={split}" in ax.get_title()
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels == [r["strategy"] for r in rows if r["split"] == split]
        assert sorted(labels) == sorted(strategies)
        assert [t.get_text() for t in ax.get_xticklabels()] == NAMES
        shown = np.asarray(ax.images[0].get_array().filled(np.nan))
        want = np.array(
            [[10 * strategies.index(s) + j + 50 * k for j in range(len(NAMES))] for s in labels],
            float,
        )
        if k == 1:
            want[labels.index(strategies[2]), -1] = np.nan
        np.testing.assert_allclose(shown, want)
        texts = [t.get_text() for t in ax.texts]
        assert texts == ["n/a" if np.isnan(v) else f"{v:.0f}" for v in want.ravel()]
        assert ("n/a" in texts) == (k == 1)
    plt.close(fig)


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["sensor_fusion", "mid_fusion"])
def test_ddp_sim_ranks_train_on_their_own_half(tiny_cache_cfg, tmp_path, strategy):
    """Under DDP each rank trains on its own half of the training rows (together all of
    them), so an epoch takes half the steps of one process. The sensor-fusion run is a
    multirun's job: Lightning starts the second rank by re-running the launcher's command
    line, which an isolated job's child process does not have, so such a job runs in the
    launcher's process."""
    import math
    import os

    probe = tmp_path / "probe"
    tests = str(Path(__file__).parent)
    multirun = strategy == "sensor_fusion"
    where = (
        ["-m", f"hydra.sweep.dir={tmp_path / 'sweep'}", "hydra.sweep.subdir=run"]
        if multirun
        else [f"hydra.run.dir={tmp_path / 'run'}"]
    )
    proc = run_cli(
        "fillsense.train",
        *where,
        f"strategy={strategy}",
        "trainer=ddp_sim",
        "modalities=[tactile,proprio]",
        "strategy.epochs=2",
        "strategy.batch_size=8",
        "strategy.batches_per_read=4",  # DDP: one step per read all the same
        *(["stacking=in_sample"] if strategy == "mid_fusion" else []),
        "unimodal=paper",
        "unimodal.tactile.epochs=1",
        "unimodal.proprio.epochs=1",
        NO_REFERENCES,
        f"+callbacks.probe={{_target_:probes.RowRecorder,out:'{probe}'}}",
        f"data.dataset_dir={tiny_cache_cfg['dataset_dir']}",
        f"data.cache_dir={tiny_cache_cfg['cache_dir']}",
        f"store_dir={tmp_path / 'store'}",
        env={"PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = tmp_path / ("sweep" if multirun else "") / "run"
    if multirun:
        assert (run_dir / "metrics.json").exists(), (run_dir / "FAILED.txt").read_text()[-2000:]
        assert "starts its own DDP processes" in (run_dir / "train.log").read_text()
    train = json.loads((run_dir / "split.json").read_text())["train"]
    n, half = len(train), math.ceil(len(train) / 2)
    ranks = [json.loads((probe / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    for epoch in ("0", "1"):
        seen = [r["epochs"][epoch] for r in ranks]
        assert [s["n_rows"] for s in seen] == [half, half], (n, seen)
        assert [s["batches"] for s in seen] == [math.ceil(half / 8)] * 2
        assert math.ceil(half / 8) < math.ceil(n / 8)  # one process would take this many
        if strategy == "sensor_fusion":
            a, b = (set(s["rows"]) for s in seen)
            assert a | b == set(train) and len(a & b) == 2 * half - n  # padding only
    assert (run_dir / "train_ddp_process_1.log").exists()  # the second rank's log
    # both ranks' validation rows, each once
    assert json.loads((run_dir / "metrics.json").read_text())["n_val"] == len(
        json.loads((run_dir / "split.json").read_text())["val"]
    )


@pytest.mark.slow
def test_cross_fit_mid_fusion_can_be_evaluated_on_the_mean_of_its_fold_nets(
    tiny_cache_cfg, tmp_path
):
    """``stacking.evaluate_with=fold_mean``: the fusion net sees at validation what it was
    trained on, the fold nets' probabilities (their mean), not the full nets'; the run
    loads back (predict, robustness) with its fold nets."""
    from fillsense.rundir.load import load_run
    from fillsense.strategies.errors import StrategyError
    from fillsense.strategies.stacking import FoldMean

    common = ["modalities=[tactile,proprio]", "stacking.folds=3", "data.split.method=sample"]
    store = tmp_path / "store"
    full = run(train_config(tiny_cache_cfg, store, "mid_fusion", common), tmp_path / "full")
    cfg = train_config(
        tiny_cache_cfg, store, "mid_fusion", [*common, "stacking.evaluate_with=fold_mean"]
    )
    mean = run(cfg, tmp_path / "mean")
    assert mean["config"]["stacking.evaluate_with"] == "fold_mean"
    trained = load_run(tmp_path / "mean")
    nets = trained.module.model.nets
    assert all(isinstance(nets[m], FoldMean) and len(nets[m].nets) == 3 for m in nets)
    batch = {
        "tactile": torch.randn(6, 15),
        "proprio": torch.randn(6, 69),
        "label": torch.zeros(6, dtype=torch.long),
    }
    with torch.no_grad():
        for m in ("tactile", "proprio"):
            folds = torch.stack([n(batch[m]).softmax(-1) for n in nets[m].nets]).mean(0)
            assert torch.allclose(nets[m](batch[m]).softmax(-1), folds, atol=1e-6)
        out = trained.module.evaluate(batch)
    assert torch.allclose(
        out.sense_probs["tactile"],
        folds.new_tensor(0)
        + torch.stack([n(batch["tactile"]).softmax(-1) for n in nets["tactile"].nets]).mean(0),
        atol=1e-6,
    )
    # the same fold nets and fusion training, another evaluation: the store reused every net
    assert full["n_val"] == mean["n_val"]
    with pytest.raises(StrategyError, match="stacking.evaluate_with"):
        run(
            train_config(
                tiny_cache_cfg,
                store,
                "mid_fusion",
                [*common, "stacking.method=in_sample", "stacking.evaluate_with=fold_mean"],
            ),
            tmp_path / "bad",
        )


@pytest.mark.slow
def test_report_of_a_sweep_over_both_splits(tiny_cache_cfg, tmp_path):
    """The demo's shape (``data.split.method=sample,recording`` in one sweep dir), tiny: the
    report puts the two protocols side by side, never pools them, and its per-lift
    accuracy is the majority verdict (``fillsense.verdicts``) of each held-out lift."""
    import csv
    from collections import defaultdict

    from fillsense.apps.train import run
    from fillsense.reporting.sweep import report
    from fillsense.verdicts import lift_verdicts

    # the jobs of such a sweep, run in this process (the sweep's launchers and isolation have
    # tests of their own: tests/test_sweep.py)
    sweep = tmp_path / "sweep"
    for strategy in ("tactile", "proprio"):
        for method in ("sample", "recording"):
            for seed in (0, 1):
                extra = [f"data.split.method={method}", f"seed={seed}", "~logger"]
                extra += WITH_REFERENCES  # the report's reference columns
                cfg = train_config(tiny_cache_cfg, tmp_path / "store", strategy, extra)
                run(cfg, sweep / f"seed={seed},split={method},strategy={strategy}")
    text = report(sweep, plots=False)
    assert "nothing else differs" in text  # the split is a column, not a variant
    with open(sweep / "table.csv") as f:
        table = {(r["strategy"], r["split"]): r for r in csv.DictReader(f)}
    assert set(table) == {(s, p) for s in ("tactile", "proprio") for p in ("sample", "recording")}
    assert all(r["n_runs"] == "2" and r["seeds"] == "0 1" for r in table.values())
    for strategy in ("tactile", "proprio"):
        accs = {p: [] for p in ("sample", "recording")}
        lifts = []
        for d in sweep.iterdir():
            if not (d / "metrics.json").exists():
                continue
            m = json.loads((d / "metrics.json").read_text())
            if m["strategy"] != strategy:
                continue
            accs[m["split"]].append(100 * m["accuracy"])
            if m["split"] == "recording":
                names = m["class_names"]
                preds, probs, truth = defaultdict(list), defaultdict(list), {}
                with open(d / "predictions.csv") as f:
                    for row in csv.DictReader(f):
                        preds[row["recording"]].append(names.index(row["pred"]))
                        probs[row["recording"]].append([float(row[f"prob_{c}"]) for c in names])
                        truth[row["recording"]] = names.index(row["label"])
                right = [
                    lift_verdicts(preds[rec], probs[rec]).majority == truth[rec] for rec in preds
                ]
                lifts.append(100 * np.mean(right))
        for split, values in accs.items():
            assert float(table[(strategy, split)]["mean_accuracy"]) == pytest.approx(
                np.mean(values), abs=0.01
            )
        rec = table[(strategy, "recording")]
        assert float(rec["per_lift_mean"]) == pytest.approx(np.mean(lifts), abs=0.01)
        assert table[(strategy, "sample")]["per_lift_mean"] == ""
        line = next(ln for ln in text.splitlines() if ln.startswith(strategy + " "))
        gap = np.mean(accs["sample"]) - np.mean(accs["recording"])
        assert f"{gap:+.1f}" in line and f"{np.mean(lifts):.1f} ±" in line
    header = next(ln for ln in text.splitlines() if ln.startswith("strategy"))
    assert header.index("paper protocol (split=sample)") < header.index(
        "lifts held out (split=recording)"
    )
    assert "leakage gap" in header and "per lift % (split=recording)" in header
    # every run carries its references: the best one beside each protocol, and per lift
    assert "best reference (split=sample)" in header
    assert "best reference per lift (split=recording)" in header
    for (_, split), row in table.items():
        assert row["best_reference"] in ("logistic_regression", "gradient_boosting")
        assert row["reference_n_seeds"] == "2" and row["vs_reference_flag"]
        assert bool(row["per_lift_best_reference"]) == (split == "recording")

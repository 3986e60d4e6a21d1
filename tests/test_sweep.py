"""Sweeps through Hydra's multirun with a real launcher, fault tolerance, resume, the report."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_TRAINING, run_cli
from fillsense.reporting.sweep import report
from fillsense.rundir.scan import collect


def _sweep(cfg: dict, sweep: Path, store: Path, cache: Path, *extra: str):
    return run_cli(
        "fillsense.train",
        "-m",
        "strategy=tactile,mid_fusion",
        "seed=0,1",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
        f"data.dataset_dir={cfg['dataset_dir']}",
        f"data.cache_dir={cache}",
        "data.ingest_workers=2",
        f"store_dir={store}",
        *[o for o in TINY_TRAINING if not o.startswith("strategy.")],
        *extra,
    )


@pytest.mark.slow
def test_sweep_with_a_failing_job_report_and_resume(tiny_dataset: Path, tmp_path: Path):
    """A sweep onto a dataset never ingested, as a first command: each job runs in an
    isolated child, where the ingestion starts its own worker processes, and the concurrent
    jobs that need the cache build it once (the other waits on the lock and reads it); a job
    that raises fails alone, the report lists it, and the same sweep again resumes."""
    sweep, store, cache = tmp_path / "sweep", tmp_path / "store", tmp_path / "cache"
    data = {"dataset_dir": str(tiny_dataset)}
    # a planted failure: mid_fusion's stacking method does not exist (tactile reads none)
    proc = _sweep(data, sweep, store, cache, "stacking.method=bogus")
    # every job ran, and the sweep failed: one summary of the jobs that did not finish
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "2 of 4 jobs of the sweep" in proc.stderr and "did not finish" in proc.stderr
    summary = (sweep / "failed_jobs.txt").read_text()
    assert (
        summary.count("\n  failed ") == 2 and summary.count("stacking.method must be one of") == 2
    )
    assert summary.splitlines()[0] in proc.stderr
    # a quiet console: the launcher's lines, the ingestion's bar, one line per finished job,
    # the failed jobs' errors and the summary; the details (Lightning's lines among them) are
    # in each job's train.log
    console = [ln for ln in (proc.stdout + proc.stderr).split("\n") if ln.strip()]
    assert len(console) <= 16, "\n".join(console)
    assert sum(line.startswith("[job ") and "accuracy" in line for line in console) == 2
    logs = "".join(p.read_text() for p in sweep.rglob("*.log"))
    assert "GPU available" in logs and "training unimodal net" in logs
    assert logs.count("ingested 14 recordings (14 built)") == 1, logs[-3000:]
    assert logs.count("is up to date") == 1, logs[-3000:]
    assert len(list(cache.glob("*/meta.json"))) == 1
    runs, failed = collect(sweep)
    assert sorted((m["strategy"], m["seed"]) for m in runs) == [("tactile", 0), ("tactile", 1)]
    assert len(failed) == 2 and all("mid_fusion" in f["run_dir"] for f in failed)
    assert all("stacking.method must be one of" in f["error"] for f in failed)
    assert all("seed=" in m["run_dir"] and "strategy=" in m["run_dir"] for m in runs)

    text = report(sweep)
    assert "FAILED" in text and "tactile" in text
    md = (sweep / "report.md").read_text()
    assert "## Failed runs" in md and md.count("mid_fusion") >= 2
    acc = [m["accuracy"] * 100 for m in runs]
    with open(sweep / "table.csv") as f:
        header, row = f.readline().strip().split(","), f.readline().strip().split(",")
    table = dict(zip(header, row, strict=True))
    assert float(table["mean_accuracy"]) == pytest.approx(np.mean(acc), abs=0.01)
    assert float(table["std_accuracy"]) == pytest.approx(np.std(acc, ddof=1), abs=0.01)
    assert table["n_runs"] == "2" and table["paper_mean"] == "74.9"
    for png in ("per_class.png", "confusion_tactile.png"):
        assert (sweep / png).stat().st_size > 1000

    # the same sweep again resumes: finished runs are skipped, nothing is trained again
    nets = sorted(store.glob("*.pt"))
    stamps = {
        m["run_dir"]: (sweep / m["run_dir"] / "metrics.json").stat().st_mtime_ns for m in runs
    }
    proc = _sweep(data, sweep, store, cache, "stacking.method=bogus")
    assert proc.returncode == 1 and "2 of 4 jobs" in proc.stderr  # the same two again
    assert sorted(store.glob("*.pt")) == nets
    assert {d: (sweep / d / "metrics.json").stat().st_mtime_ns for d in stamps} == stamps


def test_report_of_an_empty_sweep_is_a_clear_error(tmp_path: Path):
    proc = run_cli("fillsense.report", str(tmp_path))
    assert proc.returncode == 2 and "no finished run" in proc.stderr


@pytest.mark.parametrize("paper_classes", [True, False])
def test_report_numbers_are_the_runs_means(tmp_path: Path, paper_classes: bool):
    from fillsense.reporting.paper import PAPER_CLASSES

    names = sorted(PAPER_CLASSES) if paper_classes else ["a", "b"]
    for i, (strategy, acc) in enumerate([("tactile", 0.5), ("tactile", 0.7), ("soft_vote", 0.9)]):
        d = tmp_path / f"strategy={strategy},seed={i}"
        d.mkdir()
        d.joinpath("metrics.json").write_text(
            json.dumps(
                {
                    "strategy": strategy,
                    "modalities": ["tactile"]
                    if strategy == "tactile"
                    else ["proprio", "tactile", "vision"],
                    "seed": i,
                    "split": "sample",
                    "class_names": names,
                    "n_val": 10,
                    "accuracy": acc,
                    "per_class_accuracy": dict.fromkeys(names, acc),
                    "confusion_matrix": (np.eye(len(names), dtype=int) * 5).tolist(),
                    "undecided_rate": None,
                }
            )
        )
    text = report(tmp_path, plots=False)
    assert "60.0 ± 14.1" in text and "90.0 ± 0.0" in text
    # the paper's soft-vote number beside ours, only where the classes are the paper's
    assert ("83.5 ± 4.9" in text) == paper_classes
    assert ("paper Table 1" in text) == paper_classes


def test_report_lists_the_recordings_a_cache_left_out(tmp_path: Path):
    for seed in (0, 1):
        d = tmp_path / f"strategy=tactile,seed={seed}"
        d.mkdir()
        d.joinpath("metrics.json").write_text(
            json.dumps(
                {
                    "strategy": "tactile",
                    "modalities": ["tactile"],
                    "seed": seed,
                    "split": "recording",
                    "class_names": ["a", "b"],
                    "n_val": 10,
                    "accuracy": 0.5,
                    "per_class_accuracy": {"a": 0.5, "b": 0.5},
                    "confusion_matrix": [[3, 2], [3, 2]],
                    "undecided_rate": None,
                    "skipped_recordings": {"rec_0007": "rec_0007_0.mcap: corrupt"},
                }
            )
        )
    text = report(tmp_path, plots=False)
    assert "LEFT OUT rec_0007 (2 runs): rec_0007_0.mcap: corrupt" in text
    md = (tmp_path / "report.md").read_text()
    assert "## Recordings left out" in md and "`rec_0007` (2 runs)" in md


@pytest.mark.slow
def test_a_submitit_sweep_shares_the_store_and_a_killed_job_resumes(
    tiny_cache_cfg: dict, tmp_path: Path
):
    """The cluster path on one machine: Hydra's submitit_local launcher (the stand-in for
    SLURM: each job a process of its own, submitted and waited on by submitit, all at once)
    with a shared store and cache. Two jobs that need the same unimodal nets (the soft vote
    and mid fusion of seed 0) train each net once between them; a job killed mid-training
    (SIGKILL, as a preempted or out-of-memory job) and submitted again resumes from its own
    last checkpoint."""
    sweep, store = tmp_path / "sweep", tmp_path / "store"
    armed = tmp_path / "kill.armed"
    armed.touch()
    env = {
        "PYTHONPATH": os.pathsep.join(
            [str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]
        )
    }

    def submit():
        return run_cli(
            "fillsense.train",
            "-m",
            "strategy=soft_vote,mid_fusion",
            "seed=0",
            "modalities=[tactile,proprio]",
            "hydra/launcher=submitit_local",
            "hydra.launcher.cpus_per_task=1",
            "hydra.launcher.timeout_min=10",
            f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=${strategy.name}",
            f"data.dataset_dir={tiny_cache_cfg['dataset_dir']}",
            f"data.cache_dir={tiny_cache_cfg['cache_dir']}",
            f"store_dir={store}",
            *[o for o in TINY_TRAINING if not o.startswith("strategy.")],
            "stacking.folds=2",
            f"+callbacks.kill={{_target_:faults.Fault,action:kill,armed:'{armed}',"
            "run:'${strategy.name}',target:mid_fusion}",
            env=env,
        )

    proc = submit()
    # the killed job fails the sweep, in the process that submitted it (docs/sweeps.md)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "1 of 2 jobs" in proc.stderr and "failed mid_fusion: " in proc.stderr
    assert len(list((sweep / ".submitit").glob("*/*_submitted.pkl"))) == 2  # submitit's jobs
    runs, failed = collect(sweep)
    assert [m["strategy"] for m in runs] == ["soft_vote"]
    assert [f["run_dir"] for f in failed] == ["mid_fusion"]
    assert "process was killed" in failed[0]["error"]
    assert (sweep / "mid_fusion" / "checkpoints" / "last.ckpt").exists()
    # both need seed 0's tactile and proprio nets of the whole training split (mid fusion
    # its cross-fit fold nets too): no net trained twice between the two jobs
    infos = [json.loads(p.read_text()) for p in store.glob("*.json")]
    assert sorted(i["modality"] for i in infos if i["fold"] is None) == ["proprio", "tactile"]
    logs = "".join((sweep / s / "train.log").read_text() for s in ("soft_vote", "mid_fusion"))
    trained = re.findall(r"training unimodal net (\w+)", logs)
    assert sorted(trained) == sorted(p.stem for p in store.glob("*.pt")), trained

    armed.unlink()
    nets = sorted(store.glob("*.pt"))
    proc = submit()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (sweep / "failed_jobs.txt").exists()  # the last sweep's summary is gone
    runs, failed = collect(sweep)
    assert len(runs) == 2 and not failed
    log = (sweep / "mid_fusion" / "train.log").read_text()
    assert "resuming from" in log and "last.ckpt" in log
    assert "already done" in (sweep / "soft_vote" / "train.log").read_text()
    assert sorted(store.glob("*.pt")) == nets  # nothing trained again


def test_a_basic_sweep_with_a_failing_job_fails_after_the_others_ran(
    tiny_cache_cfg: dict, tmp_path: Path
):
    """Hydra's basic launcher (jobs in turn, in the launching process): the failing job
    first, the other still runs, then one summary and exit status 1."""
    sweep = tmp_path / "sweep"
    proc = run_cli(
        "fillsense.train",
        "-m",
        "strategy=tactile",
        "seed=0",
        "unimodal.tactile.batch_size=0,16",
        f"hydra.sweep.dir={sweep}",
        "hydra.sweep.subdir=batch${unimodal.tactile.batch_size}",
        f"data.dataset_dir={tiny_cache_cfg['dataset_dir']}",
        f"data.cache_dir={tiny_cache_cfg['cache_dir']}",
        f"store_dir={tmp_path / 'store'}",
        *[o for o in TINY_TRAINING if not o.startswith("strategy.")],
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    runs, failed = collect(sweep)
    assert [m["run_dir"] for m in runs] == ["batch16"]
    assert [f["run_dir"] for f in failed] == ["batch0"]
    lines = proc.stderr.strip().splitlines()
    start = next(i for i, ln in enumerate(lines) if "jobs of the sweep" in ln)
    assert "1 of 2 jobs" in lines[start]
    assert lines[start + 1].startswith("  failed batch0: ")
    assert "batch_size must be a positive integer, got 0" in lines[start + 1]
    assert (sweep / "failed_jobs.txt").read_text().splitlines() == lines[start : start + 3]


def test_a_sweep_counts_a_killed_and_a_missing_job(tmp_path: Path):
    """Jobs the record saw start and never end (their process killed with no marker) and
    jobs the sweeper planned that never started are failures too."""
    from fillsense.rundir.sweep_outcome import outcomes

    done, killed = tmp_path / "a", tmp_path / "b"
    done.mkdir()
    (done / "metrics.json").write_text("{}")
    jobs = [
        {"num": 0, "run_dir": str(done), "overrides": ["seed=0"], "ended": True},
        {"num": 1, "run_dir": str(killed), "overrides": ["seed=1"], "ended": False},
    ]
    bad = outcomes(tmp_path, jobs, [("seed=0",), ("seed=1",), ("seed=2",)])
    assert [(b.what, b.run_dir) for b in bad] == [("killed", "b"), ("missing", "seed=2")]

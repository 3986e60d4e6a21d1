"""A multirun's outcome, as a Hydra callback (``hydra.callbacks`` in conf/train.yaml).

A job is recorded when it starts and when it ends, in the process that runs it (the
launcher's own, a joblib worker, a SLURM node: every one of them sees the sweep folder), and
the record is read back when the sweep ends, in the process that launched it. A job that
failed, was killed or never ran fails the sweep: after every job has run, one summary goes to
stderr and beside the runs (``failed_jobs.txt``), and the process exits 1, so that a script,
a SLURM array's driver or a Makefile can tell. Finished runs are kept as they are; the same
command again reruns only the jobs without a result (docs/sweeps.md).

A job's outcome is read from its run directory, which says more than Hydra's job status: a
job of ours returns normally after recording its failure there (``FAILED.txt``), so that
the other jobs go on."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from fillsense.formats import run_files
from fillsense.utils.atomic import write_text

BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


@dataclass(frozen=True)
class JobOutcome:
    """One job of the sweep that did not finish."""

    what: str  # "failed", "killed" or "missing"
    run_dir: str  # relative to the sweep folder; the overrides for a job that never started
    error: str  # the first line of its error, or what is known

    def line(self) -> str:
        return f"{self.what} {self.run_dir}: {self.error}"


def _ledger(config: DictConfig) -> Path:
    return Path(str(config.hydra.sweep.dir)) / run_files.SWEEP_JOBS


def _job_key(overrides: list[str]) -> tuple[str, ...]:
    return tuple(overrides)


def planned_jobs(params: dict[str, Any], overrides: list[str]) -> list[tuple[str, ...]]:
    """Each job's overrides as Hydra's basic sweeper splits a sweep: its ``params``
    (``hydra.sweeper.params``) then the command line's ``overrides``, a later value of a key
    replacing an earlier one."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    arguments = [f"{k}={v}" for k, v in params.items()] + list(overrides)
    parsed = OverridesParser.create().parse_overrides(arguments)
    return [_job_key(job) for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


def _expected_jobs(config: DictConfig) -> list[tuple[str, ...]] | None:
    """The jobs Hydra's basic sweeper launches, or None for another sweeper (an optimiser
    chooses its jobs as it goes)."""
    sweeper = config.hydra.sweeper
    if sweeper.get("_target_") != BASIC_SWEEPER:
        return None
    params = sweeper.get("params")
    params = OmegaConf.to_container(params, resolve=True) if params is not None else {}
    try:
        return planned_jobs(params, OmegaConf.to_container(config.hydra.overrides.task))
    except Exception:  # a sweep syntax that needs the config loader (glob): count what ran
        return None


def _first_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[0] if lines else "?"


def outcomes(sweep: Path, jobs: list[dict[str, Any]], expected: list[tuple] | None):
    """(jobs that ran, the ones of them or of ``expected`` that did not finish)."""
    bad = []
    for job in sorted(jobs, key=lambda j: j["num"]):
        run_dir = Path(job["run_dir"])
        try:
            where = str(run_dir.relative_to(sweep))
        except ValueError:
            where = str(run_dir)
        if (run_dir / run_files.METRICS).exists():
            continue
        if (run_dir / run_files.FAILURE_MARKER).exists():
            bad.append(JobOutcome("failed", where, run_files.failure(run_dir)))
        elif job.get("error"):  # raised out of the job (Hydra recorded it, we did not)
            bad.append(JobOutcome("failed", where, job["error"]))
        elif not job.get("ended"):
            bad.append(
                JobOutcome("killed", where, "started and never ended: its process was killed")
            )
        else:
            bad.append(JobOutcome("failed", where, "ended with no result and no error"))
    ran = {_job_key(j["overrides"]) for j in jobs}
    for job in expected or []:
        if job not in ran:
            bad.append(JobOutcome("missing", " ".join(job) or "(no overrides)", "never started"))
    return bad


def summary(sweep: Path, n_jobs: int, bad: list[JobOutcome]) -> str:
    return "\n".join(
        [
            f"fillsense.train: {len(bad)} of {n_jobs} jobs of the sweep {sweep} did not finish:",
            *(f"  {b.line()}" for b in bad),
            "Finished runs are kept: the same command again reruns only these jobs "
            "(each failed run's FAILED.txt holds its traceback).",
        ]
    )


class SweepOutcome(Callback):
    """Fails a multirun with a failed, killed or missing job, after all of them ran."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        ledger = _ledger(config)
        shutil.rmtree(ledger, ignore_errors=True)  # an earlier sweep's record of this folder
        ledger.mkdir(parents=True, exist_ok=True)
        (ledger.parent / run_files.SWEEP_FAILURES).unlink(missing_ok=True)

    def _record(self, config: DictConfig, **entry: Any) -> None:
        hc = config.hydra
        ledger = _ledger(config)
        if not ledger.is_dir():  # a job run outside a multirun of ours
            return
        entry = {
            "num": int(hc.job.num),
            "run_dir": str(hc.runtime.output_dir),
            "overrides": list(OmegaConf.to_container(hc.overrides.task, resolve=False)),
            **entry,
        }
        write_text(ledger / f"{entry['num']}.json", json.dumps(entry))

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._record(config, ended=False)

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        from hydra.core.utils import JobStatus

        error = None
        if job_return.status == JobStatus.FAILED:
            e = job_return._return_value  # the property re-raises it
            error = _first_line(f"{type(e).__name__}: {e}")
        self._record(config, ended=True, error=error)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        ledger = _ledger(config)
        sweep = ledger.parent
        jobs = [json.loads(p.read_text()) for p in sorted(ledger.glob("*.json"))]
        expected = _expected_jobs(config)
        bad = outcomes(sweep, jobs, expected)
        if not bad:
            return
        text = summary(sweep, max(len(jobs), len(expected or [])), bad)
        write_text(sweep / run_files.SWEEP_FAILURES, text + "\n")
        print(text, file=sys.stderr, flush=True)
        sys.exit(1)

"""A run directory's format: its files' names, predictions.csv's columns, what counts as a
run's result, and the small readers and writers that more than one package shares (the train
app and the strategies' metrics write a run; the report, predict, robustness and the export
read it, none importing another). The standard library only: any floor reads and writes by it.

A run directory (``python -m fillsense.train``; a sweep job's is Hydra's ``subdir``)::

    .hydra/                      Hydra's composed config and overrides (a job started)
    split.json                   the validation split (written first: a run started)
    config.yaml                  the resolved config                \\
    model.json                   the model's inputs and nets         | what predict and
    normalisation.npz            the inputs' normalisation           | robustness rebuild
    checkpoints/final.pt         the trained weights                /  the model from
    checkpoints/last.ckpt        Lightning's last epoch: a killed run resumes from it
    metrics.json                 the result (written last: a run finished)
    predictions.csv              each validation sample's prediction
    hparams.yaml, events.out.tfevents.*   TensorBoard's (logger=tensorboard)
    FAILED.txt                   a failed run's error and traceback

The learning curves of the unimodal nets a run trains are the store's, under a log root of
their own (``<store_dir>/logs/<net>/``, ``strategies/store.py``): TensorBoard on a sweep lists
its runs, not their nets.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

METRICS = "metrics.json"
PREDICTIONS = "predictions.csv"
SPLIT = "split.json"
MODEL = "model.json"
CONFIG = "config.yaml"
NORMALISATION = "normalisation.npz"
HPARAMS = "hparams.yaml"  # TensorBoard's hyperparameters
TENSORBOARD_EVENTS = "events.out.tfevents.*"  # a glob pattern: TensorBoard's event files
CHECKPOINTS = "checkpoints"  # a folder
FINAL = "final.pt"  # the trained weights, a state dict (in CHECKPOINTS)
LAST = "last.ckpt"  # Lightning's checkpoint of the last epoch (in CHECKPOINTS)
FINAL_CHECKPOINT = f"{CHECKPOINTS}/{FINAL}"  # relative to the run directory
LAST_CHECKPOINT = f"{CHECKPOINTS}/{LAST}"
# A run that failed: the error and traceback. A sweep job's failure stays beside its config.
FAILURE_MARKER = "FAILED.txt"
HYDRA = ".hydra"  # a folder: Hydra's record of a job (its config and overrides)
# A sweep folder's own: each job's start and end (rundir/sweep_outcome.py), and the summary of
# the jobs that did not finish, written where the sweep failed.
SWEEP_JOBS = ".jobs"  # a folder: <job number>.json
SWEEP_FAILURES = "failed_jobs.txt"

# predictions.csv (``strategies.metrics.FillMetrics.write``): one row per validation sample,
# these columns first, then the strategy's own class probabilities (``prob_column``; none
# where its scores are not probabilities: a hard vote's vote shares), then each fused
# sense's (``sense_prob_column``). Every value is text; probabilities have 6 decimals.
COL_ROW = "index"  # the sample's row in the cache
COL_RECORDING = "recording"  # its lift
COL_STAMP = "stamp_ns"  # its lead stamp, by which a lift's samples are in time order
COL_LABEL = "label"  # its class's name
COL_PRED = "pred"  # the predicted class's name (``verdicts.UNDECIDED_NAME``: it abstained)
COL_CONFIDENCE = "confidence"  # the largest own probability ("" without them)
PREDICTION_COLUMNS = (COL_ROW, COL_RECORDING, COL_STAMP, COL_LABEL, COL_PRED, COL_CONFIDENCE)
_PROB = "prob_"


def prob_column(class_name: str) -> str:
    """predictions.csv's column of the strategy's own probability of ``class_name``."""
    return f"{_PROB}{class_name}"


def prob_classes(columns) -> list[str]:
    """The classes of predictions.csv's own-probability columns among ``columns``, in order."""
    return [c.removeprefix(_PROB) for c in columns if c.startswith(_PROB)]


def sense_prob_column(sense: str, class_name: str) -> str:
    """predictions.csv's column of a fused sense's probability of ``class_name``."""
    return f"p_{sense}_{class_name}"


# What a run writes as its result; a run directory holds them for its current config or not at all.
RESULTS = (
    METRICS,
    PREDICTIONS,
    SPLIT,
    MODEL,
    CONFIG,
    NORMALISATION,
    HPARAMS,
    TENSORBOARD_EVENTS,  # the old config's curves and hparams
)


class RunDirError(ValueError):
    """A run directory, or a sweep of them, that cannot be read as one; says why."""


def read_json(path: Path, required: tuple[str, ...] = ()) -> dict:
    """A run's JSON file (``path``), an object with the ``required`` keys: RunDirError names
    the file and what is wrong with it; FileNotFoundError where there is none."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise TypeError(f"a {type(data).__name__}, not an object")
        for key in required:
            data[key]  # noqa: B018 - a file without them is not a run's
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise RunDirError(f"{path}: not a run's {path.name} ({type(e).__name__}: {e})") from None
    return data


def read_metrics(run_dir: Path, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """A run's metrics.json (``strategies.metrics.FillMetrics.write``)."""
    return read_json(Path(run_dir) / METRICS, required=required)


def read_model_info(run_dir: Path) -> dict[str, Any]:
    """A trained run's model.json (``apps.train.save_run_info``)."""
    return read_json(Path(run_dir) / MODEL)


def write_failure(run_dir: Path, text: str) -> None:
    """Mark ``run_dir`` failed: the error (its last line what the report quotes)."""
    (Path(run_dir) / FAILURE_MARKER).write_text(text)


def failure(run_dir: Path) -> str:
    """A failed run's error: the last line of its marker ("?" where it is empty)."""
    text = (Path(run_dir) / FAILURE_MARKER).read_text().strip().splitlines()
    return text[-1] if text else "?"


def clear_results(run_dir: Path) -> None:
    """Remove a run's result, TensorBoard events and checkpoints (another config's)."""
    for pattern in RESULTS:
        for path in Path(run_dir).glob(pattern):
            path.unlink(missing_ok=True)
    shutil.rmtree(Path(run_dir) / CHECKPOINTS, ignore_errors=True)  # never resume from it


# A sweep job's directory name: file systems allow 255 bytes, and Hydra's override_dirname of a
# sweep over a few long keys passes that (297 characters for four selection overrides).
JOB_DIRNAME_BYTES = 200


def job_dirname(overrides: str) -> str:
    """A sweep job's directory name (conf/train.yaml's ``hydra.sweep.subdir``): Hydra's
    ``override_dirname`` as it is, or, past ``JOB_DIRNAME_BYTES``, its first 160 bytes and a
    hash of the whole, so that the job runs and the same sweep again finds the same folder."""
    raw = overrides.encode()
    if len(raw) <= JOB_DIRNAME_BYTES:
        return overrides
    digest = hashlib.sha256(raw).hexdigest()[:16]
    return f"{raw[:160].decode(errors='ignore')}~{digest}"

"""``python -m fillsense.train strategy=<name> [seed=..] [modalities=[..]]``: train and
evaluate one strategy for one seed; writes metrics.json, predictions.csv, split.json,
checkpoints and TensorBoard events into the run directory."""

from __future__ import annotations

import json
import logging
import logging.config
import re
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import hydra
import yaml
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from fillsense.formats import run_files
from fillsense.formats.inert_keys import RUN_ONLY_KEYS, YARDSTICK_KEYS
from fillsense.formats.run_files import clear_results, write_failure
from fillsense.utils.atomic import write_text
from fillsense.utils.compose import sense_subsets  # noqa: F401  (registers conf/'s resolvers)
from fillsense.utils.hashing import json_digest
from fillsense.utils.paths import CONF_DIR

log = logging.getLogger("fillsense.train")


def config_content(cfg: DictConfig) -> dict[str, Any]:
    """What a run's result depends on: the composed config, data included."""
    content = OmegaConf.to_container(cfg, resolve=True)
    # where and how it runs, and which strategies the experiments sweep, change no result
    for where in RUN_ONLY_KEYS:
        content.pop(where, None)
    return content


def reported_config(cfg: DictConfig) -> dict[str, Any]:
    """The config metrics.json keeps (``config``, for the report to group runs by): the
    config hash's less the reference learners' settings, which change no strategy figure
    (``inert_keys.YARDSTICK_KEYS``)."""
    return {k: v for k, v in config_content(cfg).items() if k not in YARDSTICK_KEYS}


def config_hash(cfg: DictConfig) -> str:
    content = config_content(cfg)
    return json_digest(content)[:16]


def job_threads(setting: Any, launcher: Any = None) -> int:
    """torch's CPU threads for one job: ``threads`` itself, or (``auto``) this process's
    cores (its CPU affinity: what SLURM or taskset gave it) shared among the jobs that the
    launcher runs at once (``hydra.launcher.n_jobs``; one for a launcher that runs them in
    turn), or the ``hydra.launcher.cpus_per_task`` that submitit gives each job. An op of a
    small net split over more threads than there are free cores waits on the descheduled
    one: two jobs of 2 threads on 2 cores train an MLP 10x slower than two of 1
    (docs/sweeps.md). ``OMP_NUM_THREADS``, where set, wins."""
    if setting != "auto":
        if not isinstance(setting, int) or isinstance(setting, bool) or setting < 1:
            raise ValueError(f"threads must be a positive integer or auto, got {setting!r}")
        return setting
    import os

    if os.environ.get("OMP_NUM_THREADS", "").isdigit():  # an explicit choice (or Lightning's
        return max(1, int(os.environ["OMP_NUM_THREADS"]))  # for the DDP ranks it starts)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    launcher = launcher or {}
    if launcher.get("cpus_per_task"):  # submitit: what each job was given
        return max(1, min(cores or 1, int(launcher.get("cpus_per_task"))))
    jobs = launcher.get("n_jobs") or 1
    if jobs < 0:  # joblib: -1 is one job per core, -2 all but one, ...
        jobs = max(1, cores + 1 + jobs)
    return max(1, (cores or 1) // jobs)


def flat_config(content: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"data.split.method": "sample", ...}``: the config's leaves by dotted key (lists
    are leaves), as metrics.json keeps them for the report to group runs by what differs."""
    out: dict[str, Any] = {}
    for k, v in content.items():
        if isinstance(v, dict) and v:
            out.update(flat_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def save_run_info(
    run_dir: Path, cfg: DictConfig, dm, modalities: list[str], nets: dict[str, dict]
) -> None:
    """What predict and robustness need to rebuild the model and its inputs without the
    training data: the resolved config, the model's inputs, the normalisation, and each
    unimodal net as selected (``nets``: its builder config, the capacity its selection
    chose)."""
    import numpy as np

    from fillsense import __version__

    OmegaConf.save(cfg, run_dir / run_files.CONFIG, resolve=True)
    info = {
        "fillsense_version": __version__,
        "strategy": cfg.strategy.name,
        "kind": cfg.strategy._target_,
        "modalities": modalities,
        "class_names": dm.class_names,
        "dims": {m: list(d) for m, d in dm.dims.items()},
        "cache": dm.meta["key"],
        "data_modalities": list(dm.settings.modalities),
        "unimodal_nets": nets,
    }
    (run_dir / run_files.MODEL).write_text(json.dumps(info, indent=1))
    np.savez(
        run_dir / run_files.NORMALISATION,
        **{
            f"{m}_{k}": v
            for m, (mean, std) in dm.norm.items()
            for k, v in (("mean", mean), ("std", std))
        },
    )


def references(cfg: DictConfig, dm, modalities: list[str], threads: int) -> dict | None:
    """The run's reference learners (``cfg.reference``, conf/reference/; None where off):
    fitted on its training rows of its senses' cached features, scored on its validation rows,
    once per cache, rows and senses in the store (``fillsense.references``), with at most the
    job's ``threads``: metrics.json's ``reference``, its ``fit_seconds`` null."""
    from fillsense.references import ReferenceSettings, fit_references

    raw = cfg.get("reference")
    settings = ReferenceSettings.of(OmegaConf.to_container(raw, resolve=True) if raw else None)
    if settings is None:
        return None
    found = fit_references(dm, modalities, settings, cfg.store_dir, threads)
    # metrics.json is the same file for the same config (a run repeated, another machine):
    # the fit's seconds, a measurement of this machine at that moment, stay in the store's
    # file (<store_dir>/references/<key>.json) and the log
    return {**found, "fit_seconds": None}


def reference_scalars(reference: dict[str, Any]) -> dict[str, float]:
    """TensorBoard's scalars of the references: ``reference/<learner>/accuracy`` and, where
    there is one, ``reference/<learner>/lift_accuracy``."""
    return {
        f"reference/{name}/{key}": float(v[key])
        for name, v in reference["learners"].items()
        for key in ("accuracy", "lift_accuracy")
        if v.get(key) is not None
    }


def flat_numbers(report: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """A strategy's ``report`` as TensorBoard scalars: each number by its path
    (``ensemble/weights/grip``), a list's by its index."""
    out: dict[str, float] = {}
    items = report.items() if isinstance(report, dict) else enumerate(report)
    for k, v in items:
        key = f"{prefix}{k}"
        if isinstance(v, dict | list):
            out.update(flat_numbers(v, f"{key}/"))
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[key] = float(v)
    return out


def _fit_loaders(train, val):
    """A LightningDataModule whose hooks call ``train()`` and ``val()`` for the loaders."""
    import lightning as L

    class _FitLoaders(L.LightningDataModule):
        def train_dataloader(self):
            return train()

        def val_dataloader(self):
            return val()

    return _FitLoaders()


def _stamp_callback(stamp: dict[str, str]):
    """A Lightning callback that writes ``stamp`` (config hash, data key) into every
    checkpoint, so that a resume can tell its own run's checkpoint from another config's."""
    import lightning as L

    class ConfigStamp(L.Callback):
        def on_save_checkpoint(self, trainer, pl_module, checkpoint) -> None:
            checkpoint["fillsense"] = dict(stamp)

    return ConfigStamp()


def _resumable(last: Path, stamp: dict[str, str]) -> bool:
    """Whether ``last`` is a checkpoint of this very config and data; another's is removed."""
    import torch

    if not last.exists():
        return False
    try:
        found = torch.load(last, map_location="cpu", weights_only=True).get("fillsense")
    except Exception as e:  # a truncated file: the kill came while it was written
        found = f"unreadable ({type(e).__name__})"
    if found == stamp:
        return True
    log.warning(
        "%s is not a checkpoint of this config and data (its stamp: %s; this run: %s): "
        "not resumed, training starts from scratch",
        last,
        found,
        stamp,
    )
    shutil.rmtree(last.parent, ignore_errors=True)
    return False


def run(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    import lightning as L
    import torch

    from fillsense.data import build_datamodule
    from fillsense.strategies.config import strategy_of, with_aliases
    from fillsense.strategies.errors import StrategyError
    from fillsense.strategies.metrics import FillMetrics
    from fillsense.strategies.store import ModelStore

    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = with_aliases(cfg)
    threads = job_threads(cfg.get("threads", "auto"))
    torch.set_num_threads(threads)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    s = cfg.strategy
    strategy = strategy_of(s)
    modalities = strategy.senses(cfg.modalities, list(cfg.data.modalities))
    strategy.check(modalities, list(cfg.data.modalities), cfg)
    dm = build_datamodule(cfg.data, load=modalities)
    dm.prepare_data()
    dm.setup("fit")
    dm.save_split(run_dir / run_files.SPLIT)
    metrics_cb = FillMetrics(
        dm.class_names,
        can_abstain=strategy.can_abstain,
        scores_are_probabilities=strategy.scores_are_probabilities,
        # the accuracy per lift, where the validation lifts are whole (the report's figure)
        lifts=(dm.recordings, dm.stamps) if dm.splitter.keeps_lifts_whole else None,
        sequential=strategy.sequential,
    )
    stamp = {"config_hash": config_hash(cfg), "cache": dm.meta["key"]}
    logger = instantiate(cfg.logger, save_dir=str(run_dir)) if cfg.get("logger") else False
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values()]
    trainer = instantiate(
        cfg.trainer,
        max_epochs=strategy.epochs,
        logger=logger,
        callbacks=[metrics_cb, _stamp_callback(stamp), *callbacks],
        default_root_dir=str(run_dir),
    )
    # the nets the store trains for this run log their learning curves in the store, under a
    # log root of their own: TensorBoard on the runs lists the runs, not their nets
    store = ModelStore(cfg.store_dir, log_curves=bool(logger))
    module, train_loader = strategy.build(cfg, dm, store, modalities, world_size=trainer.world_size)
    save_run_info(run_dir, cfg, dm, modalities, store.nets)
    if (train_loader is not None) != strategy.trains:
        raise StrategyError(
            f"strategy {s.name}: {s._target_} says trains={strategy.trains} but its build gave "
            f"{'a' if train_loader is not None else 'no'} training loader"
        )
    if strategy.trains:
        # a run killed midway goes on from its last epoch (same run directory, same config)
        last = run_dir / run_files.LAST_CHECKPOINT
        resume = _resumable(last, stamp)
        if resume:
            log.info("resuming from %s", last)
        # the loaders are built in Lightning's hooks, after DDP's process group is up, so
        # that each rank trains on its own share of the rows
        trainer.fit(
            module,
            datamodule=_fit_loaders(train_loader, lambda: strategy.eval_loader(dm, dm.val_rows)),
            ckpt_path=str(last) if resume else None,
        )
    trainer.validate(module, dataloaders=strategy.eval_loader(dm, dm.val_rows), verbose=False)
    header = {
        "strategy": s.name,
        "modalities": modalities,
        "seed": int(cfg.seed),
        # the split's name (sample, recording, group=<column>) and whether it held lifts whole
        "split": dm.splitter.protocol,
        "lifts_held_out": dm.splitter.keeps_lifts_whole,
        **(
            {"fold": dm.config.split.fold, "folds": dm.config.split.folds}
            if dm.config.split.folds
            else {}
        ),
        "recipe": cfg.unimodal.get("name"),  # conf/unimodal/: paper or selected
        # a sample's scores read its lift up to it: the last sample's are the lift's verdict
        "sequential": strategy.sequential,
        # bad recordings its cache left out (data.on_bad_recording=skip), with their errors
        "skipped_recordings": dm.meta.get("skipped", {}),
        "config_hash": stamp["config_hash"],
        "config": flat_config(json.loads(json.dumps(reported_config(cfg), default=str))),
    }
    if trainer.global_rank != 0:
        return {}
    reference = references(cfg, dm, modalities, threads)
    own = strategy.report(module.model)  # what the strategy says of itself (its weights)
    metrics = metrics_cb.write(run_dir, header, dm.index, beside={**own, "reference": reference})
    path = run_dir / run_files.FINAL_CHECKPOINT
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(module.state_dict(), path)
    if logger:
        if reference:  # the references' scores as scalars (at the run's last step)
            logger.log_metrics(reference_scalars(reference), step=trainer.global_step)
        if own_scalars := flat_numbers(own):
            logger.log_metrics(own_scalars, step=trainer.global_step)
        logger.log_hyperparams(
            {
                "strategy": s.name,
                "modalities": ",".join(modalities),
                "seed": int(cfg.seed),
                "split": dm.splitter.protocol,
                "recipe": str(cfg.unimodal.get("name")),
            },
            {
                "hp/accuracy": metrics["accuracy"],
                **(
                    {"hp/ece": metrics["ece"], "hp/nll": metrics["nll"]}
                    if metrics["ece"] is not None
                    else {}
                ),
                **(
                    {"hp/lift_accuracy": metrics["lift_accuracy"]}
                    if metrics["lift_accuracy"] is not None
                    else {}
                ),
                **{
                    f"hp/acc_{c}": v
                    for c, v in metrics["per_class_accuracy"].items()
                    if v is not None  # no validation sample of that class
                },
                **{
                    f"hp/reference_{name}_accuracy": v["accuracy"]
                    for name, v in (reference or {}).get("learners", {}).items()
                    if "accuracy" in v
                },
            },
        )
        # Lightning closed the logger when validate ended; the hparams opened its writer
        # again: closed, so they are on disk now and the sweep's process keeps no thread
        logger.finalize("success")
        # Lightning wrote hparams.yaml ({}) when validate ended, and keeps a file it finds
        write_text(
            Path(logger.log_dir) / run_files.HPARAMS,
            yaml.safe_dump(dict(logger.hparams), sort_keys=False),
        )
    log.info(
        "%s %s seed %d: accuracy %.3f on %d validation samples (store: %d trained, %d reused)",
        s.name,
        modalities,
        cfg.seed,
        metrics["accuracy"],
        metrics["n_val"],
        len(store.trained),
        len(store.reused),
    )
    return metrics


def attempt(cfg: DictConfig, run_dir: Path) -> tuple[dict[str, Any] | None, int]:
    """``run``, with a failure recorded in the run directory: (metrics, exit status)."""
    from fillsense.ingest import DataConfigError, IngestError
    from fillsense.strategies.errors import StrategyError

    try:
        return run(cfg, run_dir), 0
    except Exception as e:
        # The sweep goes on; the marker tells the report (and the user) what happened. A
        # failed run has no result, even where it got as far as writing one.
        (run_dir / run_files.METRICS).unlink(missing_ok=True)
        write_failure(run_dir, traceback.format_exc())
        if isinstance(e, StrategyError | DataConfigError | IngestError):
            print(f"fillsense.train: error: {e}", file=sys.stderr)
            return None, 2
        log.exception("run failed")
        return None, 1


def _attempt_in_child(
    cfg: DictConfig, run_dir: Path, logging_cfg: dict | None, verbose: bool = False
) -> tuple[dict[str, Any] | None, int]:
    from fillsense.utils.console import quiet_console

    if logging_cfg:
        logging.config.dictConfig(logging_cfg)  # the job's own log file, as in the parent
    quiet_console(verbose)
    return attempt(cfg, run_dir)


def attempt_isolated(
    cfg: DictConfig, run_dir: Path, logging_cfg: dict | None, verbose: bool = False
) -> tuple[dict[str, Any] | None, int]:
    """``attempt`` in a child process, so that a killed run (the out-of-memory killer picks
    the process that holds the data) fails alone: a launcher loses the whole sweep when one
    of its workers dies. The child is kept for the next job of this worker."""
    from joblib.externals.loky import get_reusable_executor
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    cfg = cfg.copy()
    OmegaConf.resolve(cfg)  # the child has no Hydra context for ${hydra:...}
    executor = get_reusable_executor(max_workers=1, timeout=300)
    try:
        return executor.submit(_attempt_in_child, cfg, run_dir, logging_cfg, verbose).result()
    except TerminatedWorkerError as e:
        codes = re.search(r"exit codes of the workers are \{([^}]*)\}", str(e))
        message = (
            f"the run's process was killed ({codes[1] if codes else 'exit status unknown'}): "
            "out of memory, or a signal; "
            f"the same sweep again resumes it from {run_files.LAST_CHECKPOINT}"
        )
        write_failure(run_dir, f"{e}\n{message}\n")
        log.error("%s: %s", run_dir, message)
        return None, 1


def starts_own_processes(trainer_cfg: DictConfig) -> bool:
    """Whether Lightning will start the ranks itself (DDP on this machine): it re-runs the
    launcher's command line for them, which an isolated child does not have. Under SLURM or
    torchrun the ranks come from outside."""
    if str(trainer_cfg.get("devices", 1)) == "1" and int(trainer_cfg.get("num_nodes", 1)) == 1:
        return False
    try:
        trainer = instantiate(trainer_cfg, logger=False, enable_checkpointing=False)
    except Exception:
        return False  # the run itself will say what is wrong with the trainer config
    env = getattr(trainer.strategy, "cluster_environment", None)
    return trainer.world_size > 1 and not (env is not None and env.creates_processes_externally)


@hydra.main(config_path=str(CONF_DIR), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    from hydra.types import RunMode

    from fillsense.utils.console import quiet_console

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    sweeping = hc.mode == RunMode.MULTIRUN
    verbose = bool(hc.verbose)  # hydra.verbose=true (or a logger's name): details on the console
    quiet_console(verbose, lightning=False)
    started = time.perf_counter()
    if (run_dir / run_files.METRICS).exists():
        previous = run_files.read_metrics(run_dir)
        if previous.get("config_hash") == config_hash(cfg):
            # a re-run of the same sweep resumes: finished runs are kept as they are
            log.info("%s has metrics.json of this config: already done, skipped", run_dir)
            print(
                f"{cfg.strategy.name} seed={cfg.seed}: accuracy {previous['accuracy']:.4f} "
                f"(already done, kept: {run_dir})",
                flush=True,
            )
            return previous["accuracy"]
        log.warning(
            "%s holds a run of another config (data or settings changed): its result is "
            "removed and the run starts again",
            run_dir,
        )
        clear_results(run_dir)
    (run_dir / run_files.FAILURE_MARKER).unlink(missing_ok=True)
    try:
        cfg.threads = job_threads(cfg.get("threads", "auto"), hc.launcher)
    except ValueError as e:
        print(f"fillsense.train: error: {e}", file=sys.stderr)
        sys.exit(2)
    isolate = sweeping and cfg.isolate_jobs
    if isolate and starts_own_processes(cfg.trainer):
        log.info("the trainer starts its own DDP processes: the job runs in the launcher's process")
        isolate = False
    if not isolate:
        # Lightning takes seconds to import: only a process that trains loads it (a job kept
        # as done does not, nor a launcher's worker whose jobs train in an isolated child)
        quiet_console(verbose)
    if isolate:
        logging_cfg = OmegaConf.to_container(hc.job_logging, resolve=True)
        metrics, status = attempt_isolated(cfg, run_dir, logging_cfg, verbose)
    else:
        metrics, status = attempt(cfg, run_dir)
    if status:
        if sweeping:
            return None
        sys.exit(status)
    if metrics:
        job = f"[job {hc.job.num}] " if sweeping else ""
        print(
            f"{job}{cfg.strategy.name} seed={cfg.seed}: accuracy {metrics['accuracy']:.4f} "
            f"(n_val {metrics['n_val']}) in {time.perf_counter() - started:.1f} s; "
            f"details in {run_dir / 'train.log'}",
            flush=True,
        )
        return metrics["accuracy"]
    return None

"""A trained run directory, loaded back: config, model, normalisation, validation split."""

from __future__ import annotations

from dataclasses import dataclass
from difflib import get_close_matches
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fillsense import __version__
from fillsense.formats import run_files
from fillsense.formats.run_files import RunDirError
from fillsense.rundir.scan import (
    finished_runs,
    finished_trained_runs,
    group_runs,
    lifts_held_out,
    mean_std,
)


class RunError(RunDirError):
    """A directory that is not a usable trained run; says what is missing."""


GIVEN = "the run given"  # TrainedRun.picked where the path was the run itself


@dataclass
class TrainedRun:
    path: Path
    cfg: DictConfig
    info: dict
    module: torch.nn.Module
    norm: dict[str, tuple[np.ndarray, np.ndarray]]
    picked: str = GIVEN  # why this run, where a sweep directory was given
    strategy: Any = None  # its kind (strategies.kinds.Strategy): how its batches are laid out

    @property
    def which(self) -> str | None:
        """Which run of a sweep was picked, and why (None: the run was given itself): what
        the apps print, so a user knows what answered."""
        return None if self.picked == GIVEN else f"run: {self.path} ({self.picked})"

    @property
    def modalities(self) -> list[str]:
        return self.info["modalities"]

    @property
    def class_names(self) -> list[str]:
        return self.info["class_names"]


def pick_run(path: Path, strategy: str | None = None) -> tuple[Path, str]:
    """``path`` itself, or the best finished run (of ``strategy``) below a sweep directory,
    and why it picked that run. In a sweep over both splits the best validation accuracy is
    a sample-split run's, which saw other frames of its validation lifts (leaky): the
    runs whose split held whole lifts out (recording, group splits) are preferred."""
    if not path.is_dir():
        raise RunError(
            f"{path}: no such directory" if not path.exists() else f"{path}: not a directory"
        )
    if (path / run_files.MODEL).exists():
        return path, GIVEN
    try:
        runs = finished_trained_runs(path, strategy)
        held = sorted({str(info.get("strategy")) for _, info in finished_trained_runs(path)})
    except RunDirError as e:
        raise RunError(str(e)) from None
    if not runs and strategy and held:
        near = get_close_matches(strategy, held, n=1)
        raise RunError(
            f"{path}: no trained run of strategy {strategy!r}"
            + (f" (did you mean {near[0]!r}?)" if near else "")
            + f"; the sweep holds {', '.join(held)}"
        )
    if not runs:
        raise RunError(
            f"{path}: no trained run ({run_files.MODEL} + {run_files.FINAL_CHECKPOINT})"
            + (f" of strategy {strategy}" if strategy else "")
            + "; train one with python -m fillsense.train"
        )
    splits = {info.get("split") for _, info in runs}
    held_out = [r for r in runs if lifts_held_out(r[1])]  # whole lifts (or groups) held out
    pool = held_out or runs
    held_splits = {str(info.get("split")) for _, info in held_out}
    best, info = max(pool, key=lambda r: r[1]["accuracy"])  # the first of equals
    why = f"the best of {len(pool)} runs" + (f" of {strategy}" if strategy else "")
    why += f" (validation accuracy {info['accuracy'] * 100:.1f} %, split={info.get('split')})"
    if held_out and len(splits) > 1:
        why += (
            f"; of the lifts-held-out runs (split={', '.join(sorted(held_splits))}), "
            f"not the {len(runs) - len(pool)} "
            "sample-split runs, whose accuracy is inflated by frames of their validation lifts"
        )
    if len(pool) > 1:
        why += "\n" + group_note(path, best)
    return best, why


def group_note(sweep: Path, best: Path) -> str:
    """The picked run's group (the report's: strategy, senses, variant and split, over
    seeds) as mean +- std: the best of several runs is a maximum, which overstates what the
    picked model will do on new lifts; its group's mean does not."""
    optimistic = "the maximum over runs is optimistic"
    try:
        runs = finished_runs(sweep)
    except RunDirError as e:
        return f"its group's mean over seeds is unknown ({e}); {optimistic}"
    picked = next(m for m in runs if m["path"] == best)
    group = group_runs(runs).group_of(picked)
    mean, std = mean_std([m["accuracy"] for m in group.runs])
    senses = "+".join(picked["modalities"])
    name = f"{group.strategy} ({senses})" + (f" [{group.variant}]" if group.variant else "")
    n = len(group.runs)
    return (
        f"its group, {name} over {n} seed{'s' * (n != 1)}: "
        f"{mean:.1f} ± {std:.1f} %; {optimistic}, "
        "expect about the group's mean on new lifts"
    )


def load_run(path: Path, strategy: str | None = None) -> TrainedRun:
    from fillsense.strategies.config import strategy_of, with_aliases
    from fillsense.strategies.errors import StrategyError

    path, picked = pick_run(Path(path), strategy)
    try:
        info = run_files.read_model_info(path)
        cfg = OmegaConf.load(path / run_files.CONFIG)
        state = torch.load(path / run_files.FINAL_CHECKPOINT, weights_only=True)
        with np.load(path / run_files.NORMALISATION) as z:
            norm = {m: (z[f"{m}_mean"], z[f"{m}_std"]) for m in info["dims"]}
    except FileNotFoundError as e:
        raise RunError(f"{path}: incomplete run, {Path(e.filename).name} is missing") from None
    except RunDirError as e:  # a model.json that does not parse
        raise RunError(str(e)) from None
    major = lambda v: v.split(".")[0]  # noqa: E731
    if major(info.get("fillsense_version", "0")) != major(__version__):
        raise RunError(
            f"{path}: trained with fillsense {info.get('fillsense_version')}, this "
            f"is {__version__}; retrain the run"
        )
    try:
        cfg = with_aliases(cfg)  # a run of the old strategy.stacking/folds keys
        run_strategy = strategy_of(cfg.strategy)
    except StrategyError as e:
        raise RunError(f"{path}: {e}") from None
    from fillsense.ingest import DataConfigError
    from fillsense.strategies.recipes import with_selected_nets

    try:
        # the nets as the run's selection chose them (their capacity), not the recipe's default
        built = with_selected_nets(cfg, info.get("unimodal_nets"))
        module = run_strategy.skeleton(
            built, info["dims"], len(info["class_names"]), info["modalities"]
        )
    except DataConfigError as e:
        raise RunError(
            f"{path}: its data config does not parse ({e}); a run of an older fillsense "
            "(streams without a type): retrain it"
        ) from None
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise RunError(
            f"{path}: checkpoint does not fit the run's config ({str(e)[:200]}); "
            "the config or fillsense changed since it was trained"
        ) from None
    module.eval()
    return TrainedRun(
        path=path,
        cfg=cfg,
        info=info,
        module=module,
        norm=norm,
        picked=picked,
        strategy=run_strategy,
    )

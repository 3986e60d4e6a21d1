"""A trained run directory, loaded back: config, model, normalisation, validation split."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fillsense import __version__


class RunError(ValueError):
    """A directory that is not a usable trained run; says what is missing."""


@dataclass
class TrainedRun:
    path: Path
    cfg: DictConfig
    info: dict
    module: torch.nn.Module
    norm: dict[str, tuple[np.ndarray, np.ndarray]]

    @property
    def modalities(self) -> list[str]:
        return self.info["modalities"]

    @property
    def class_names(self) -> list[str]:
        return self.info["class_names"]


def find_run(path: Path, strategy: str | None = None) -> Path:
    """``path`` itself, or the best finished run of that strategy below a sweep directory."""
    if (path / "model.json").exists():
        return path
    best, best_acc = None, -1.0
    for m in sorted(path.rglob("metrics.json")):
        info = json.loads(m.read_text())
        if strategy and info.get("strategy") != strategy:
            continue
        if (m.parent / "model.json").exists() and info["accuracy"] > best_acc:
            best, best_acc = m.parent, info["accuracy"]
    if best is None:
        raise RunError(
            f"{path}: no trained run (model.json + checkpoints/final.pt)"
            + (f" of strategy {strategy}" if strategy else "")
            + "; train one with python -m fillsense.train"
        )
    return best


def load_run(path: Path, strategy: str | None = None) -> TrainedRun:
    from fillsense.strategies.build import module_skeleton

    path = find_run(Path(path), strategy)
    try:
        info = json.loads((path / "model.json").read_text())
        cfg = OmegaConf.load(path / "config.yaml")
        state = torch.load(path / "checkpoints" / "final.pt", weights_only=True)
        with np.load(path / "normalisation.npz") as z:
            norm = {m: (z[f"{m}_mean"], z[f"{m}_std"]) for m in info["dims"]}
    except FileNotFoundError as e:
        raise RunError(f"{path}: incomplete run, {Path(e.filename).name} is missing") from None
    major = lambda v: v.split(".")[0]  # noqa: E731
    if major(info.get("fillsense_version", "0")) != major(__version__):
        raise RunError(
            f"{path}: trained with fillsense {info.get('fillsense_version')}, this "
            f"is {__version__}; retrain the run"
        )
    module = module_skeleton(cfg, info["dims"], len(info["class_names"]), info["modalities"])
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise RunError(
            f"{path}: checkpoint does not fit the run's config ({str(e)[:200]}); "
            "the config or fillsense changed since it was trained"
        ) from None
    module.eval()
    return TrainedRun(path=path, cfg=cfg, info=info, module=module, norm=norm)

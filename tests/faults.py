"""Faults planted into a run through its config (``+callbacks.<name>=...``), for the
reliability tests: a Lightning callback that, in the one run it is aimed at and while its
``armed`` file exists, kills its own process or raises at the start of an epoch."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import lightning as L


class PlantedFault(RuntimeError):
    pass


class Fault(L.Callback):
    def __init__(self, action: str, armed: str, run: str, target: str, epoch: int = 1) -> None:
        if action not in ("kill", "raise"):
            raise ValueError(f"action must be kill or raise, got {action!r}")
        self.action, self.armed, self.epoch = action, Path(armed), epoch
        self.aimed = run == target

    def on_train_epoch_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if not (self.aimed and trainer.current_epoch == self.epoch and self.armed.exists()):
            return
        if self.action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise PlantedFault(f"planted fault at epoch {self.epoch}")

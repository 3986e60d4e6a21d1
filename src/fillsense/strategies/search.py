"""Model selection's inner fits: the candidate nets of one sense (its capacities) trained side
by side on one fold's rows, each early-stopped on its own inner metric and kept at its best
epoch; and, where the recipe says so (``folds_at_once``), every fold's candidates in the same
fit, each fold's nets on its own rows' batches. One Lightning fit serves them all: a small
net's step costs more in framework overhead than in arithmetic, and the candidates share the
rows, the batches and the epochs. The sum of their losses gives each net exactly its own
gradient, AdamW updates each parameter by its own state, and a net without rows in a step has
no gradient and is not updated, so every net trains as it would alone (up to float
rounding)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field

import lightning as L
import torch
from lightning.pytorch.utilities import CombinedLoader
from torch import nn
from torch.nn import functional as F

from fillsense.strategies.calibration import EPS, calibrated_nll, ece, nll
from fillsense.strategies.modules import Batch, Classifier

# What the inner set's early stopping watches (selection.monitor); accuracy is maximised,
# the losses minimised.
MONITORS = ("loss", "calibrated_loss", "accuracy")


class CandidatesModule(Classifier):
    """The candidate nets of one sense; ``folds[i]``: the fold whose rows net ``i`` trains
    and is validated on (all 0: one fold's fit). A training batch is a dict of each fold's
    read (None where that fold's loader is done this epoch, ``CombinedLoader`` of mode
    ``max_size``), each validation loader one fold's inner rows (``dataloader_idx`` its fold).
    A stopped net (``stopped``) takes no further step and is no longer evaluated."""

    def __init__(
        self,
        *,
        nets: list[nn.Module],
        modality: str,
        optimizer: Callable,
        step_rows: int,
        folds: list[int] | None = None,
        group_settings: list[dict] | None = None,
        lr_schedule: Callable | None = None,
    ) -> None:
        super().__init__(optimizer=optimizer, step_rows=step_rows, lr_schedule=lr_schedule)
        self.nets, self.modality = nn.ModuleList(nets), modality
        self.folds = folds or [0] * len(nets)
        self.group_settings = group_settings or [{} for _ in nets]
        self.stopped = [False] * len(nets)

    def configure_optimizers(self):
        # One parameter group per distinct setting (a linear model's larger lr), each scaled
        # alike by the schedule. Not a group per net: AdamW updates each parameter by its own
        # state either way, and its fused update runs once per group (15 groups a step cost
        # an MLP selection 2-5 % more time, with the same accuracies).
        groups: dict[str, dict] = {}
        for net, settings in zip(self.nets, self.group_settings, strict=True):
            key = json.dumps(settings, sort_keys=True)
            groups.setdefault(key, {**settings, "params": []})["params"] += net.parameters()
        optimizer = self.optimizer_factory(list(groups.values()))
        if self.lr_schedule_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": self.lr_schedule_factory(optimizer)}

    def active(self, fold: int | None = None) -> list[int]:
        return [
            i
            for i, (s, f) in enumerate(zip(self.stopped, self.folds, strict=True))
            if not s and fold in (None, f)
        ]

    def training_step(self, batch: dict[int, Batch | None], batch_idx: int) -> None:
        # Each fold's read stepped through in step_rows parts, the folds' i-th parts in one
        # step: a fold whose read has fewer parts sits out the last steps, as its fit alone
        # would have ended its epoch there.
        if not all(isinstance(f, int) for f in batch):
            raise TypeError(
                "CandidatesModule trains on batches of each fold's read (search.fold_loaders), "
                f"got one keyed {sorted(batch)}"
            )
        reads = {
            f: b for f, b in batch.items() if b is not None and self.active(f) and len(b["label"])
        }
        if not reads:
            return
        opt, size = self.optimizers(), self.step_rows
        steps = max(-(-len(b["label"]) // size) for b in reads.values())
        for step in range(steps):
            start = step * size
            losses, rows = [], []
            for f, b in reads.items():
                labels = b["label"][start : start + size]
                if not len(labels):
                    continue
                x = b[self.modality][start : start + size]
                for i in self.active(f):
                    losses.append(F.cross_entropy(self.nets[i](x), labels))
                    rows.append((i, len(labels)))
            stacked = torch.stack(losses)
            self._epoch_losses.append((rows, stacked.detach()))
            opt.zero_grad()  # to None: a net without rows in this step is not updated
            self.manual_backward(stacked.sum())
            opt.step()

    def epoch_train_loss(self) -> dict[int, float]:
        """Each active net's mean training loss of this epoch so far (read when the epoch's
        validation runs, before the epoch ends)."""
        sums: dict[int, float] = {}
        counts: dict[int, int] = {}
        for rows, losses in getattr(self, "_epoch_losses", []):
            for (i, n), loss in zip(rows, losses.tolist(), strict=True):
                sums[i] = sums.get(i, 0.0) + loss * n
                counts[i] = counts.get(i, 0) + n
        return {i: sums[i] / counts[i] for i in sums if not self.stopped[i]}

    def on_train_epoch_end(self) -> None:
        if (schedule := self.lr_schedulers()) is not None:
            schedule.step()  # manual optimization: Lightning leaves it to the module

    def validation_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> dict:
        x = batch[self.modality]
        return {
            "logits": {i: self.nets[i](x) for i in self.active(dataloader_idx)},
            "label": batch["label"],
        }


def fold_loaders(train: list, val: list) -> tuple[CombinedLoader, list]:
    """The loaders of a ``CandidatesModule`` fit over these folds' rows: one training
    batch per step holding each fold's read (each fold's loader shuffles by its own seed
    and epoch, so a fold sees the batches it would alone), and one validation loader per
    fold."""
    return CombinedLoader(dict(enumerate(train)), mode="max_size"), list(val)


@dataclass
class CandidateFit:
    """One candidate's fit on one fold: its best epoch (0-based), the epochs it ran, the
    inner rows' logits of each epoch it ran (``logits``, in loader order; ``labels``) and its
    best inner metric (``best_value``)."""

    best_epoch: int = -1
    best_value: float = float("nan")
    epochs_run: int = 0
    logits: list[torch.Tensor] = field(default_factory=list)
    labels: torch.Tensor | None = None
    state: dict[str, torch.Tensor] | None = None
    wait: int = 0


class InnerSelection(L.Callback):
    """Each of one fold's candidates' inner metrics every validation epoch (``inner/loss``
    (NLL), ``inner/accuracy``, ``inner/ece``, ``inner/calibrated_loss`` where it is the
    monitor; and ``train/loss``) to its own TensorBoard logger (``loggers[j]``, or none), its
    best epoch's weights kept (in memory) and its early stop: no improvement of ``monitor`` by
    more than ``min_delta`` for ``patience`` epochs. ``nets``: the candidates' places in the
    module's nets (default the first ``n``), ``fold`` the validation loader of their inner
    rows. The fit stops when every net of the module has stopped."""

    def __init__(
        self,
        n: int,
        monitor: str,
        patience: int,
        min_delta: float,
        loggers: list,
        nets: list[int] | None = None,
        fold: int = 0,
    ) -> None:
        if monitor not in MONITORS:
            raise ValueError(f"monitor must be one of {MONITORS}, got {monitor!r}")
        self.monitor, self.patience, self.min_delta = monitor, patience, min_delta
        self.nets = list(range(n)) if nets is None else list(nets)
        if len(self.nets) != n:
            raise ValueError(f"{n} candidates, but {len(self.nets)} places: {self.nets}")
        self.fold = fold
        self.fits = [CandidateFit() for _ in range(n)]
        self.loggers = loggers
        self._logits: dict[int, list[torch.Tensor]] = {}
        self._labels: list[torch.Tensor] = []

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self._logits, self._labels = {}, []

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0
    ) -> None:
        if dataloader_idx != self.fold:
            return
        for i, z in outputs["logits"].items():
            self._logits.setdefault(i, []).append(z.detach().float().cpu())
        self._labels.append(outputs["label"].detach().cpu())

    def _better(self, value: float, best: float) -> bool:
        if best != best:  # nan: the first epoch
            return True
        if self.monitor == "accuracy":
            return value > best + self.min_delta
        return value < best - self.min_delta

    def on_validation_epoch_end(self, trainer, pl_module: CandidatesModule) -> None:
        if trainer.sanity_checking or not self._labels:
            return
        labels, epoch = torch.cat(self._labels), trainer.current_epoch
        train_loss = pl_module.epoch_train_loss()
        for j, i in enumerate(self.nets):
            if i not in self._logits:
                continue  # stopped
            fit, logits = self.fits[j], torch.cat(self._logits[i])
            fit.logits.append(logits)
            fit.labels, fit.epochs_run = labels, epoch + 1
            probs = logits.softmax(-1)
            values = {  # what calibration() gives, less its reliability bins
                "loss": nll(probs, labels),
                "accuracy": float((probs.argmax(-1) == labels).float().mean()),
                "ece": ece(probs, labels),
            }
            if self.monitor == "calibrated_loss":
                # the loss after temperature scaling: what the probabilities rank right,
                # without the over-confidence that one temperature takes away afterwards
                values["calibrated_loss"] = calibrated_nll(probs.clamp_min(EPS).log(), labels)
            value = values[self.monitor]
            if self._better(value, fit.best_value):
                fit.best_value, fit.best_epoch, fit.wait = value, epoch, 0
                fit.state = {
                    k: v.detach().clone() for k, v in pl_module.nets[i].state_dict().items()
                }
            else:
                fit.wait += 1
                if fit.wait >= self.patience:
                    pl_module.stopped[i] = True
            if self.loggers[j]:
                scalars = {f"inner/{k}": v for k, v in values.items()}
                if i in train_loss:
                    scalars["train/loss"] = train_loss[i]
                for tag, v in scalars.items():
                    self.loggers[j].experiment.add_scalar(tag, v, epoch)
        if all(pl_module.stopped):
            trainer.should_stop = True

    def on_fit_end(self, trainer, pl_module: CandidatesModule) -> None:
        for j, (i, fit) in enumerate(zip(self.nets, self.fits, strict=True)):
            if fit.state is not None:  # every candidate left at its best epoch's weights
                pl_module.nets[i].load_state_dict(fit.state)
            if self.loggers[j]:
                self.loggers[j].experiment.close()  # its writer thread and file

"""Model selection's inner fits: the candidate nets of one sense (its capacities) trained side
by side on one fold's rows, each early-stopped on its own inner metric and kept at its best
epoch. One Lightning fit serves them all: a small net's step costs more in framework
overhead than in arithmetic, and the candidates share the rows, the batches and the epochs.
The sum of their losses gives each candidate exactly its own gradient and AdamW updates each
parameter by its own state, so every candidate trains as it would alone (up to float
rounding)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import lightning as L
import torch
from torch import nn
from torch.nn import functional as F

from fillsense.strategies.calibration import EPS, calibrated_nll, calibration
from fillsense.strategies.modules import Batch, Classifier

# What the inner set's early stopping watches (selection.monitor); accuracy is maximised,
# the losses minimised.
MONITORS = ("loss", "calibrated_loss", "accuracy")


class CandidatesModule(Classifier):
    """The candidate nets of one sense, trained on the same batches; a stopped candidate
    (``stopped``) takes no further step and is no longer evaluated."""

    def __init__(
        self,
        *,
        nets: list[nn.Module],
        modality: str,
        optimizer: Callable,
        step_rows: int,
        group_settings: list[dict] | None = None,
        lr_schedule: Callable | None = None,
    ) -> None:
        super().__init__(optimizer=optimizer, step_rows=step_rows, lr_schedule=lr_schedule)
        self.nets, self.modality = nn.ModuleList(nets), modality
        self.group_settings = group_settings or [{} for _ in nets]
        self.stopped = [False] * len(nets)

    def configure_optimizers(self):
        # one parameter group per candidate: its own settings (a linear model's larger lr),
        # each scaled alike by the schedule
        groups = [
            {"params": list(net.parameters()), **settings}
            for net, settings in zip(self.nets, self.group_settings, strict=True)
        ]
        optimizer = self.optimizer_factory(groups)
        if self.lr_schedule_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": self.lr_schedule_factory(optimizer)}

    def active(self) -> list[int]:
        return [i for i, s in enumerate(self.stopped) if not s]

    def train_logits(self, batch: Batch) -> torch.Tensor:
        x = batch[self.modality]
        return torch.stack([self.nets[i](x) for i in self.active()])

    def _train_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        losses = torch.stack([F.cross_entropy(z, labels) for z in logits])
        self._epoch_losses.append((losses.detach(), len(labels)))
        return losses.sum()

    def epoch_train_loss(self) -> dict[int, float]:
        """Each active candidate's mean training loss of this epoch so far (read when the
        epoch's validation runs, before the epoch ends)."""
        if not getattr(self, "_epoch_losses", None):
            return {}
        losses, counts = zip(*self._epoch_losses, strict=True)
        weights = torch.tensor(counts, dtype=losses[0].dtype)
        mean = (torch.stack(losses) * weights[:, None]).sum(0) / weights.sum()
        return dict(zip(self.active(), mean.tolist(), strict=True))

    def on_train_epoch_end(self) -> None:
        if (schedule := self.lr_schedulers()) is not None:
            schedule.step()  # manual optimization: Lightning leaves it to the module

    def validation_step(self, batch: Batch, batch_idx: int) -> dict:
        x = batch[self.modality]
        return {"logits": {i: self.nets[i](x) for i in self.active()}, "label": batch["label"]}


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
    """Each candidate's inner metrics every validation epoch (``inner/loss`` (NLL),
    ``inner/accuracy``, ``inner/ece``, ``inner/calibrated_loss`` where it is the monitor; and
    ``train/loss``) to its own TensorBoard logger (``loggers[i]``, or none), its best epoch's
    weights kept (in memory) and its early stop: no improvement of ``monitor`` by more than
    ``min_delta`` for ``patience`` epochs. The fit stops when every candidate has."""

    def __init__(
        self, n: int, monitor: str, patience: int, min_delta: float, loggers: list
    ) -> None:
        if monitor not in MONITORS:
            raise ValueError(f"monitor must be one of {MONITORS}, got {monitor!r}")
        self.monitor, self.patience, self.min_delta = monitor, patience, min_delta
        self.fits = [CandidateFit() for _ in range(n)]
        self.loggers = loggers
        self._logits: dict[int, list[torch.Tensor]] = {}
        self._labels: list[torch.Tensor] = []

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self._logits, self._labels = {}, []

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0
    ) -> None:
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
        for i, parts in self._logits.items():
            fit, logits = self.fits[i], torch.cat(parts)
            fit.logits.append(logits)
            fit.labels, fit.epochs_run = labels, epoch + 1
            probs = logits.softmax(-1)
            cal = calibration(probs, labels)
            values = {
                "loss": cal["nll"],
                "accuracy": float((probs.argmax(-1) == labels).float().mean()),
                "ece": cal["ece"],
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
            if self.loggers[i]:
                scalars = {f"inner/{k}": v for k, v in values.items()}
                if i in train_loss:
                    scalars["train/loss"] = train_loss[i]
                for tag, v in scalars.items():
                    self.loggers[i].experiment.add_scalar(tag, v, epoch)
        if all(pl_module.stopped):
            trainer.should_stop = True

    def on_fit_end(self, trainer, pl_module: CandidatesModule) -> None:
        for i, fit in enumerate(self.fits):
            if fit.state is not None:  # every candidate left at its best epoch's weights
                pl_module.nets[i].load_state_dict(fit.state)
            if self.loggers[i]:
                self.loggers[i].experiment.flush()

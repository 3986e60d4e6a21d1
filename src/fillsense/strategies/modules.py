"""One LightningModule per strategy. Each ``evaluate`` returns the same record, which the
shared metrics callback collects: final prediction, final class scores, and for fusion
strategies each modality's class probabilities."""

from __future__ import annotations

from collections.abc import Callable

import lightning as L
import torch
from torch import nn
from torch.nn import functional as F

from fillsense.strategies.voting import VOTE_RULES, hard_vote, product_vote, soft_vote

Batch = dict[str, torch.Tensor]


class Classifier(L.LightningModule):
    """``step_rows``: rows per optimizer step. A training batch may hold several steps' rows
    (the loader reads ``batches_per_read`` batches at once); they are stepped through one by
    one, the same updates as one batch per step, while Lightning's fixed cost per batch,
    larger than a tiny MLP's whole step, is paid once for all of them
    (benchmarks/bench_train.py). Hence manual optimization, and ``lr_schedule`` (a factory
    of a torch scheduler over the optimizer) is stepped here once per epoch."""

    def __init__(
        self,
        optimizer: Callable | None = None,
        step_rows: int | None = None,
        lr_schedule: Callable | None = None,
    ) -> None:
        super().__init__()
        self.optimizer_factory = optimizer
        self.lr_schedule_factory = lr_schedule
        self.step_rows = step_rows
        self.automatic_optimization = False

    def evaluate(self, batch: Batch) -> dict:
        raise NotImplementedError

    def train_logits(self, batch: Batch) -> torch.Tensor:
        raise NotImplementedError

    def training_step(self, batch: Batch, batch_idx: int) -> None:
        opt = self.optimizers()
        n = len(batch["label"])
        size = self.step_rows or n
        for start in range(0, n, size):
            part = {k: v[start : start + size] for k, v in batch.items()}
            loss = self._train_loss(self.train_logits(part), part["label"])
            opt.zero_grad()
            self.manual_backward(loss)
            opt.step()

    def validation_step(self, batch: Batch, batch_idx: int) -> dict:
        out = self.evaluate(batch)
        out.update(label=batch["label"], index=batch["index"])
        return out

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = self.optimizer_factory(params)
        if self.lr_schedule_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": self.lr_schedule_factory(optimizer)}

    def _train_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        loss = F.cross_entropy(logits, labels)
        # Kept here, logged once per epoch: self.log on every step costs more than a tiny
        # MLP's whole step (and a list append, unlike a tensor attribute, is free).
        self._epoch_losses.append((loss.detach(), len(labels)))
        return loss

    def on_train_epoch_start(self) -> None:
        self._epoch_losses: list[tuple[torch.Tensor, int]] = []

    def on_train_epoch_end(self) -> None:
        if self._epoch_losses:
            losses, counts = zip(*self._epoch_losses, strict=True)
            stacked = torch.stack(losses)
            weights = torch.tensor(counts, dtype=stacked.dtype, device=stacked.device)
            self.log("train/loss", (stacked * weights).sum() / weights.sum())
        if (schedule := self.lr_schedulers()) is not None:
            schedule.step()  # manual optimization: Lightning leaves it to the module


def _probs_record(logits: torch.Tensor) -> dict:
    probs = logits.softmax(-1)
    return {"pred": probs.argmax(-1), "probs": probs, "modality_probs": {}}


class UnimodalModule(Classifier):
    """One sense, one net (the paper's CNN or MLP)."""

    def __init__(
        self,
        *,
        net: nn.Module,
        modality: str,
        optimizer: Callable | None = None,
        step_rows: int | None = None,
        lr_schedule: Callable | None = None,
    ):
        super().__init__(optimizer, step_rows, lr_schedule)
        self.net, self.modality = net, modality

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.net(batch[self.modality])

    def train_logits(self, batch: Batch) -> torch.Tensor:
        return self(batch)

    def evaluate(self, batch: Batch) -> dict:
        logits = self(batch)
        return {**_probs_record(logits), "logits": logits}


def _modality_probs(nets: nn.ModuleDict, batch: Batch) -> dict[str, torch.Tensor]:
    """Class probabilities of each sense present in the batch (a missing sense is absent)."""
    return {m: nets[m](batch[m]).softmax(-1) for m in sorted(nets.keys()) if m in batch}


class VoteModule(Classifier):
    """Hard (one vote per sense, ties undecided), soft (summed probabilities) or product
    (summed log-probabilities minus (n-1) log priors: the posterior of senses independent
    given the class) voting over trained unimodal nets. ``prior``: the class frequencies of
    the training split, which the product rule needs (a buffer: saved with the run)."""

    def __init__(
        self, *, nets: dict[str, nn.Module], rule: str, prior: torch.Tensor | None = None
    ) -> None:
        super().__init__()
        if rule not in VOTE_RULES:
            raise ValueError(f"rule must be one of {VOTE_RULES}, got {rule!r}")
        self.nets, self.rule = nn.ModuleDict(nets), rule
        if rule == "product":
            if prior is None:
                raise ValueError("the product rule needs the class prior (training split)")
            if not bool((prior > 0).all()):
                # divided by n-1 times, a zero prior wins every vote: smooth it first
                raise ValueError(
                    f"the product rule's prior must be positive (class_prior), got {prior}"
                )
            self.register_buffer("log_prior", prior.double().log().float())

    def evaluate(self, batch: Batch) -> dict:
        per = _modality_probs(self.nets, batch)
        stacked = torch.stack(list(per.values()))  # (M, N, C)
        if self.rule == "hard":
            pred = hard_vote(stacked.argmax(-1), stacked.shape[-1])
            scores = F.one_hot(stacked.argmax(-1), stacked.shape[-1]).float().mean(0)
        elif self.rule == "product":
            scores = product_vote(stacked, self.log_prior)
            pred = scores.argmax(-1)
        else:
            pred = soft_vote(stacked)
            scores = stacked.mean(0)
        return {"pred": pred, "probs": scores, "modality_probs": per}


class MidFusionModule(Classifier):
    """A net trained on the concatenated class probabilities of frozen unimodal nets. It
    trains on feature batches ``{"features", "label"}`` (in-sample or out-of-fold outputs) and
    is evaluated on raw batches through the unimodal nets, each giving ``num_classes``
    probabilities."""

    def __init__(
        self,
        *,
        nets: dict[str, nn.Module],
        fusion: nn.Module,
        num_classes: int,
        optimizer: Callable | None = None,
        step_rows: int | None = None,
    ) -> None:
        super().__init__(optimizer, step_rows)
        self.num_classes = num_classes
        self.nets = nn.ModuleDict(nets)
        for p in self.nets.parameters():
            p.requires_grad_(False)
        self.fusion = fusion

    def features(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        per = _modality_probs(self.nets, batch)
        n = len(batch["label"]) if "label" in batch else len(next(iter(per.values())))
        c = self.num_classes
        # A missing sense says nothing: a uniform distribution in its place.
        blocks = [
            per[m] if m in per else torch.full((n, c), 1.0 / c, device=self.device)
            for m in sorted(self.nets.keys())
        ]
        return torch.cat(blocks, dim=1), per

    def train_logits(self, batch: Batch) -> torch.Tensor:
        return self.fusion(batch["features"])

    def evaluate(self, batch: Batch) -> dict:
        feats, per = self.features(batch)
        out = _probs_record(self.fusion(feats))
        out["modality_probs"] = per
        return out


class SensorFusionModule(Classifier):
    """One net over the raw senses, trained end to end. ``shapes``: one sample's shape of
    each sense (an image's channels first), what a missing sense is fed in."""

    def __init__(
        self,
        *,
        net: nn.Module,
        modalities: list[str],
        shapes: dict[str, tuple[int, ...]],
        optimizer: Callable | None = None,
        step_rows: int | None = None,
    ) -> None:
        super().__init__(optimizer, step_rows)
        self.net, self.modalities = net, sorted(modalities)
        self.shapes = {m: tuple(shapes[m]) for m in self.modalities}

    def forward(self, batch: Batch) -> torch.Tensor:
        inputs = {}
        for m in self.modalities:
            if m in batch:
                inputs[m] = batch[m]
            else:
                # A missing sense is fed as its training mean: zeros after normalisation.
                n, device = len(batch["label"]), batch["label"].device
                inputs[m] = torch.zeros(n, *self.shapes[m], device=device)
        return self.net(inputs)

    def train_logits(self, batch: Batch) -> torch.Tensor:
        return self(batch)

    def evaluate(self, batch: Batch) -> dict:
        return _probs_record(self(batch))

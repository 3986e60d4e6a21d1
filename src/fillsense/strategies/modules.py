"""The LightningModules: a strategy's inference path (``inference``, a plain ``nn.Module``)
wrapped for training and validation. ``evaluate`` gives the path's ``Evaluation``, which the
shared metrics callback collects with each row's label and index."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import lightning as L
import torch
from torch.nn import functional as F

from fillsense.formats.batch_keys import LIFT_KEY, present_key
from fillsense.strategies.inference import (
    SENSE_DROPOUT_MODES,
    Batch,
    Evaluation,
    Inference,
    MidFusionInference,
    TemporalInference,
    TemporalMidInference,
    drop_senses,
    missing_probs,
    paired,
    sample_keep_mask,
    sense_probs,
)


@dataclass
class Validated:
    """One validation batch's evaluation, with its rows' labels and cache indices."""

    evaluation: Evaluation
    label: torch.Tensor
    index: torch.Tensor


class Classifier(L.LightningModule):
    """``step_rows``: rows per optimizer step. A training batch may hold several steps' rows
    (the loader reads ``batches_per_read`` batches at once); they are stepped through one by
    one, the same updates as one batch per step, while Lightning's fixed cost per batch,
    larger than a tiny MLP's whole step, is paid once for all of them
    (benchmarks/bench_train.py). Hence manual optimization, and ``lr_schedule`` (a factory
    of a torch scheduler over the optimizer) is stepped here once per epoch.
    ``sense_dropout``: each training sample drops each of the model's senses with this
    probability (at least one kept), through the missing-sense path evaluation uses, so that
    a fusion learns to answer without a failed sensor. ``sense_dropout_mode``: ``replace``,
    the sample is seen with its senses dropped; ``paired``, it is seen both whole and dropped
    in the same step (the loss their mean), so that learning to do without a sense takes
    nothing from the steps with every sense."""

    def __init__(
        self,
        model: Inference | None = None,
        *,
        optimizer: Callable | None = None,
        step_rows: int | None = None,
        lr_schedule: Callable | None = None,
        sense_dropout: float = 0.0,
        sense_dropout_mode: str = "replace",
    ) -> None:
        super().__init__()
        if sense_dropout_mode not in SENSE_DROPOUT_MODES:
            raise ValueError(
                f"sense_dropout_mode must be one of {SENSE_DROPOUT_MODES}, "
                f"got {sense_dropout_mode!r}"
            )
        self.model = model  # None: a module of its own kind (search.CandidatesModule)
        self.optimizer_factory = optimizer
        self.lr_schedule_factory = lr_schedule
        self.step_rows = step_rows
        self.sense_dropout = float(sense_dropout)
        self.sense_dropout_mode = sense_dropout_mode
        self.automatic_optimization = False

    def evaluate(self, batch: Batch) -> Evaluation:
        return self.model.evaluate(batch)

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.model(batch)

    def train_logits(self, batch: Batch) -> torch.Tensor:
        """The logits of a training batch as ``with_dropout`` made it."""
        return self.model.logits(batch)

    def with_dropout(self, batch: Batch) -> Batch:
        """A training batch with its senses dropped per sample (``sense_dropout``); paired,
        the batch whole and then dropped, its rows twice."""
        if not self.sense_dropout:
            return batch
        dropped = self.dropped(batch)
        return paired(batch, dropped) if self.sense_dropout_mode == "paired" else dropped

    def dropped(self, batch: Batch) -> Batch:
        return drop_senses(batch, self.model.senses, self.sense_dropout)

    def training_step(self, batch: Batch, batch_idx: int) -> None:
        opt = self.optimizers()
        n = len(batch["label"])
        size = self.step_rows or n
        for start in range(0, n, size):
            part = {k: v[start : start + size] for k, v in batch.items()}
            loss = self.train_loss(part)
            opt.zero_grad()
            self.manual_backward(loss)
            opt.step()

    def validation_step(self, batch: Batch, batch_idx: int) -> Validated:
        return Validated(self.evaluate(batch), batch["label"], batch["index"])

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = self.optimizer_factory(params)
        if self.lr_schedule_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": self.lr_schedule_factory(optimizer)}

    def train_loss(self, batch: Batch) -> torch.Tensor:
        batch = self.with_dropout(batch)
        return self._train_loss(self.train_logits(batch), batch["label"])

    def _train_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return self._recorded(F.cross_entropy(logits, labels), len(labels))

    def _recorded(self, loss: torch.Tensor, rows: int) -> torch.Tensor:
        # Kept here, logged once per epoch: self.log on every step costs more than a tiny
        # MLP's whole step (and a list append, unlike a tensor attribute, is free).
        self._epoch_losses.append((loss.detach(), rows))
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


class SensorFusionModule(Classifier):
    """``sense_loss``: the weight, against the fused output's, of the mean over senses of each
    sense head's loss (``SensorFusionNet(sense_heads=True)``: a classifier on each arm's
    output alone), over the rows where that sense is present. 0: the fused output's alone.
    An arm trained only through the join learns what the other senses lack, which is not
    enough when they are the ones that fail."""

    def __init__(self, model: Inference, *, sense_loss: float = 0.0, **kwargs) -> None:
        super().__init__(model, **kwargs)
        self.sense_loss = float(sense_loss)

    def train_loss(self, batch: Batch) -> torch.Tensor:
        if not self.sense_loss:
            return super().train_loss(batch)
        batch = self.with_dropout(batch)
        labels = batch["label"]
        logits, per_sense = self.model.sense_logits(batch)
        loss = F.cross_entropy(logits, labels)
        loss = loss + self.sense_loss * sense_heads_loss(per_sense, labels, batch)
        return self._recorded(loss, len(labels))


def sense_heads_loss(
    per_sense: dict[str, torch.Tensor], labels: torch.Tensor, batch: Batch
) -> torch.Tensor:
    """The mean over senses of each sense head's cross-entropy, over the rows where that
    sense is present (``batch``'s presence masks; none: every row)."""
    own = []
    for m, sense_logits in per_sense.items():
        loss = F.cross_entropy(sense_logits, labels, reduction="none")
        present = batch.get(present_key(m))
        if present is None:
            own.append(loss.mean())
        else:
            own.append((loss * present).sum() / present.sum().clamp(min=1))
    return torch.stack(own).mean()


class WholeLiftLoss:
    """The sequential kinds' loss, on batches of whole lifts: two targets at every sample, its
    verdict so far and that sample's own evidence (the frame encoder's logits) alone. The
    verdict's gradient reaches a sample's evidence only through the running mean over the
    lift; the second term trains each sample's evidence as a frame strategy's net is trained
    (rows of whole lifts are correlated, and without it the evidence of a lift's frames can
    be wrong one by one while their mean is right). In the first ``frame_epochs`` epochs the
    batches are of shuffled samples (``FillDataModule.lift_batches``' ``frames_first``) and
    the evidence is the only target. ``sense_loss``: the weight of the frame encoder's sense
    heads' loss (``SensorFusionModule``), in every epoch. ``lift_sense_dropout``: whether
    the lift epochs drop senses too (else only the frame epochs do). Mixed in before the
    module kind."""

    def __init__(
        self,
        model: Inference,
        *,
        frame_epochs: int = 0,
        sense_loss: float = 0.0,
        lift_sense_dropout: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(model, **kwargs)
        self.frame_epochs, self.sense_loss = int(frame_epochs), float(sense_loss)
        self.lift_sense_dropout = bool(lift_sense_dropout)

    def train_loss(self, batch: Batch) -> torch.Tensor:
        lifts = self.current_epoch >= self.frame_epochs
        if self.lift_sense_dropout or not lifts:
            batch = self.with_dropout(batch)
        labels = batch["label"]
        evidence, heads = self.evidence(batch)
        loss = F.cross_entropy(evidence, labels)
        if lifts:
            loss = F.cross_entropy(self.verdicts(evidence, batch), labels) + loss
        if self.sense_loss:
            loss = loss + self.sense_loss * sense_heads_loss(heads, labels, batch)
        return self._recorded(loss, len(labels))


class TemporalModule(WholeLiftLoss, Classifier):
    """A temporal path (``TemporalInference``) trained on whole lifts (``WholeLiftLoss``)."""

    model: TemporalInference

    def evidence(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Each row's own evidence (the frame encoder's logits) and, with sense heads, each
        head's logits."""
        inputs = self.model.inputs(batch)
        if self.sense_loss:
            return self.model.net.frame.outputs(inputs)
        return self.model.net.frame(inputs), {}

    def verdicts(self, evidence: torch.Tensor, batch: Batch) -> torch.Tensor:
        return self.model.net.sequence(evidence, batch.get(LIFT_KEY))


class MidFusionModule(Classifier):
    """Mid fusion trains its fusion net on feature batches ``{"features", "label"}`` (the
    unimodal nets' in-sample or out-of-fold outputs) and is validated on raw batches through
    the unimodal nets."""

    model: MidFusionInference

    def __init__(self, model: MidFusionInference, **kwargs) -> None:
        super().__init__(model, **kwargs)
        # each validation batch's unimodal probabilities, with its rows: (index, per sense)
        self._sense_probs: dict[tuple[int, int], tuple[torch.Tensor, dict]] = {}

    def train_logits(self, batch: Batch) -> torch.Tensor:
        return self.model.fusion(batch["features"])

    def validation_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> Validated:
        # The unimodal nets are frozen, so their probabilities of a validation batch are the
        # same every epoch: each batch's are computed in the first epoch only (the CNN's
        # forward over the validation rows was most of a mid fusion run's validation).
        key = (dataloader_idx, batch_idx)
        held = self._sense_probs.get(key)
        if held is None or not torch.equal(held[0], batch["index"]):
            held = (batch["index"], sense_probs(self.model.nets, batch))
            self._sense_probs[key] = held
        return Validated(self.model.evaluate(batch, held[1]), batch["label"], batch["index"])

    def dropped(self, batch: Batch) -> Batch:
        # a dropped sense's block of probabilities is what a missing sense gives; in a batch
        # of lifts, for the whole lift (as drop_senses)
        features = batch["features"]
        n, k, c = len(features), len(self.model.senses), self.model.num_classes
        keep = sample_keep_mask(batch, n, k, self.sense_dropout)
        missing = missing_probs(n, c, features)[:, None, :]
        features = torch.where(keep[..., None], features.view(n, k, c), missing).view(n, k * c)
        return {**batch, "features": features}


class TemporalMidModule(WholeLiftLoss, MidFusionModule):
    """Temporal mid fusion trains on batches of whole lifts of features (``{"features",
    "label", LIFT_KEY}``: the unimodal nets' outputs, as mid fusion's), as the temporal
    strategy does (``WholeLiftLoss``)."""

    model: TemporalMidInference

    def evidence(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.model.fusion.frame(batch["features"]), {}

    def verdicts(self, evidence: torch.Tensor, batch: Batch) -> torch.Tensor:
        return self.model.fusion.sequence(evidence, batch[LIFT_KEY])

"""Each strategy's path from normalised senses to class scores as a plain ``nn.Module``,
without Lightning: what its LightningModule (``modules``) wraps for training and validation,
and what predict, robustness and an exported model run. ``forward`` gives the class scores
(N, C); ``evaluate`` the whole ``Evaluation``. A sense absent from the batch is missing, and
so is a sample's sense where the batch's ``present_key(sense)`` mask is False (sense dropout
in training, a sensor failing for some samples): the policy for it is here, once
(``missing_probs``, ``missing_input``, ``where_present``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from fillsense.formats.batch_keys import LIFT_KEY, present_key
from fillsense.strategies.voting import VoteRule

Batch = dict[str, torch.Tensor]


@dataclass
class Evaluation:
    """What a strategy says about a batch: its prediction (N,) (``voting.UNDECIDED`` where it
    abstains), its class scores (N, C) (probabilities, or a hard vote's vote shares), each
    fused sense's class probabilities, and the logits where the scores are a softmax of them."""

    pred: torch.Tensor
    scores: torch.Tensor
    sense_probs: dict[str, torch.Tensor] = field(default_factory=dict)
    logits: torch.Tensor | None = None

    def cpu(self) -> Evaluation:
        return Evaluation(
            pred=self.pred.detach().cpu(),
            scores=self.scores.detach().cpu(),
            sense_probs={m: p.detach().cpu() for m, p in self.sense_probs.items()},
            logits=None if self.logits is None else self.logits.detach().cpu(),
        )


def batch_length(batch: Batch, senses: list[str]) -> int:
    # shape[0], not len(): under torch.export a symbolic batch size stays symbolic (an
    # exported path takes any number of rows)
    for m in senses:
        if m in batch:
            return batch[m].shape[0]
    if "label" in batch:
        return batch["label"].shape[0]
    raise ValueError(f"a batch with none of the senses {senses} and no labels: nothing to size")


def missing_probs(n: int, num_classes: int, like: torch.Tensor) -> torch.Tensor:
    """A missing sense's class probabilities: uniform (it says nothing)."""
    return torch.full((n, num_classes), 1.0 / num_classes, device=like.device)


def missing_input(n: int, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """A missing sense's raw input: its training mean, zeros after normalisation."""
    return torch.zeros(n, *shape, device=like.device)


def where_present(x: torch.Tensor, batch: Batch, sense: str, missing: torch.Tensor) -> torch.Tensor:
    """``x`` (a sense's input or probabilities, (N, ...)) with ``missing`` in the rows whose
    sense the batch's mask says is missing."""
    present = batch.get(present_key(sense))
    if present is None:
        return x
    return torch.where(present.view(-1, *([1] * (x.dim() - 1))), x, missing)


def keep_mask(n: int, k: int, p: float, device: torch.device | str = "cpu") -> torch.Tensor:
    """(n, k) bool: each of k senses kept with probability 1 - p, independently per sample,
    at least one kept (a sample that drew none keeps one, drawn uniformly)."""
    keep = torch.rand(n, k, device=device) >= p
    none = ~keep.any(1)
    if none.any():
        keep[none, torch.randint(k, (int(none.sum()),), device=device)] = True
    return keep


def sample_keep_mask(batch: Batch, n: int, k: int, p: float) -> torch.Tensor:
    """(n, k) bool: ``keep_mask`` for the n rows of ``batch``, drawn per row, or in a batch of
    lifts (``LIFT_KEY``) per lift: there the sample is the lift, and a failed sensor stays
    failed for the whole lift."""
    device = _any_tensor(batch).device
    lift = batch.get(LIFT_KEY)
    if lift is None:
        return keep_mask(n, k, p, device)
    _, of_row = torch.unique(lift, return_inverse=True)
    return keep_mask(int(of_row.max()) + 1, k, p, device)[of_row]


def drop_senses(batch: Batch, senses: list[str], p: float) -> Batch:
    """``batch`` with each sample's senses dropped with probability ``p`` (at least one kept,
    ``sample_keep_mask``): their presence masks, combined with any the batch holds."""
    keep = sample_keep_mask(batch, batch_length(batch, senses), len(senses), p)
    out = dict(batch)
    for j, m in enumerate(senses):
        old = batch.get(present_key(m))
        out[present_key(m)] = keep[:, j] if old is None else keep[:, j] & old
    return out


# How a training sample meets sense dropout (strategy.sense_dropout_mode): replaced by its
# dropped copy, or seen beside it (modules.Classifier).
SENSE_DROPOUT_MODES = ("replace", "paired")


def paired(batch: Batch, dropped: Batch) -> Batch:
    """``batch`` and its ``dropped`` copy as one batch of twice the rows (the whole batch
    first). A presence mask that only the copy holds is all present in the whole half; in a
    batch of lifts the copy's lifts get ids of their own, each still one run of rows."""
    n = len(batch["label"])
    out = {}
    for key, copy in dropped.items():
        whole = batch.get(key)
        if whole is None:  # a mask the dropout added
            whole = torch.ones_like(copy)
        elif key == LIFT_KEY:
            copy = copy + (whole.max() + 1 if n else 0)
        out[key] = torch.cat([whole, copy])
    return out


def _any_tensor(batch: Batch) -> torch.Tensor:
    return next(iter(batch.values()))


def scored(logits: torch.Tensor, sense_probs: dict | None = None) -> Evaluation:
    probs = logits.softmax(-1)
    return Evaluation(probs.argmax(-1), probs, sense_probs or {}, logits)


class Inference(nn.Module):
    """A strategy's inference path. ``senses``: the senses it reads."""

    senses: list[str]

    def evaluate(self, batch: Batch) -> Evaluation:
        raise NotImplementedError

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.evaluate(batch).scores

    def logits(self, batch: Batch) -> torch.Tensor:
        """What its training loss reads (a kind that trains this path end to end)."""
        raise NotImplementedError(f"{type(self).__name__} is not trained end to end")


def sense_probs(nets: nn.ModuleDict, batch: Batch) -> dict[str, torch.Tensor]:
    """Class probabilities of each sense present in the batch (a missing one is absent)."""
    return {m: nets[m](batch[m]).softmax(-1) for m in sorted(nets.keys()) if m in batch}


class UnimodalInference(Inference):
    """One sense, one net (the paper's CNN or MLP)."""

    def __init__(self, net: nn.Module, sense: str) -> None:
        super().__init__()
        self.net, self.sense, self.senses = net, sense, [sense]

    def logits(self, batch: Batch) -> torch.Tensor:
        return self.net(batch[self.sense])

    def evaluate(self, batch: Batch) -> Evaluation:
        return scored(self.logits(batch))


class VoteInference(Inference):
    """Decision fusion of unimodal nets by a vote rule (``voting``) over the senses present.
    ``prior``: the training split's class frequencies, for a rule that needs them (a buffer:
    saved with the run)."""

    def __init__(
        self, nets: dict[str, nn.Module], rule: VoteRule, prior: torch.Tensor | None = None
    ) -> None:
        super().__init__()
        self.nets, self.rule, self.senses = nn.ModuleDict(nets), rule, sorted(nets)
        if rule.needs_prior:
            if prior is None:
                raise ValueError(f"the {rule.name} rule needs the class prior (training split)")
            if not bool((prior > 0).all()):
                # divided by n-1 times, a zero prior wins every vote: smooth it first
                raise ValueError(
                    f"the {rule.name} rule's prior must be positive (class_prior), got {prior}"
                )
            self.register_buffer("log_prior", prior.double().log().float())
        else:
            self.log_prior = None

    def evaluate(self, batch: Batch) -> Evaluation:
        per = sense_probs(self.nets, batch)
        probs = torch.stack(list(per.values()))
        masks = [batch.get(present_key(m)) for m in per]
        if all(k is None for k in masks):  # a rule of two arguments works as it always did
            pred, scores = self.rule(probs, self.log_prior)
        else:
            every = torch.ones(probs.shape[1], dtype=torch.bool, device=probs.device)
            present = torch.stack([every if k is None else k for k in masks])
            pred, scores = self.rule(probs, self.log_prior, present)
        return Evaluation(pred, scores, per)


class MidFusionInference(Inference):
    """A net on the concatenated class probabilities of frozen unimodal nets, each giving
    ``num_classes`` of them (its input width: ``in_dim``)."""

    def __init__(self, nets: dict[str, nn.Module], fusion: nn.Module, num_classes: int) -> None:
        super().__init__()
        self.nets, self.senses = nn.ModuleDict(nets), sorted(nets)
        for p in self.nets.parameters():
            p.requires_grad_(False)
        self.fusion, self.num_classes = fusion, num_classes

    @staticmethod
    def in_dim(senses: list[str], num_classes: int) -> int:
        return len(senses) * num_classes

    def features(
        self, batch: Batch, per: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The fusion net's input and each present sense's probabilities (``per``: those
        already computed for this batch, ``sense_probs``)."""
        per = sense_probs(self.nets, batch) if per is None else per
        n = batch_length(batch, self.senses)
        blocks = []
        for m in self.senses:
            uniform = missing_probs(n, self.num_classes, _any_tensor(batch))
            blocks.append(where_present(per[m], batch, m, uniform) if m in per else uniform)
        return torch.cat(blocks, dim=1), per

    def evaluate(self, batch: Batch, per: dict[str, torch.Tensor] | None = None) -> Evaluation:
        feats, per = self.features(batch, per)
        return scored(self.fusion(feats), per)


class TemporalMidInference(MidFusionInference):
    """Mid fusion over a lift's samples in time order: ``fusion`` is a temporal net
    (``nets.TemporalNet``) whose frame encoder reads the unimodal nets' probabilities of each
    sample. As ``TemporalInference``: each row's scores read its lift's rows up to it, so a
    lift's last row holds the verdict on the whole lift; a batch without ``LIFT_KEY`` is one
    lift."""

    def logits(self, batch: Batch) -> torch.Tensor:
        return self.outputs(batch)[0]

    def outputs(
        self, batch: Batch, per: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's scores (its verdict so far) and its own evidence, both logits (N, C)."""
        return self.fusion.outputs(self.features(batch, per)[0], batch.get(LIFT_KEY))

    def evaluate(self, batch: Batch, per: dict[str, torch.Tensor] | None = None) -> Evaluation:
        feats, per = self.features(batch, per)
        return scored(self.fusion(feats, batch.get(LIFT_KEY)), per)

    def step(
        self, batch: Batch, state: tuple[torch.Tensor, ...]
    ) -> tuple[Evaluation, tuple[torch.Tensor, ...]]:
        """One more sample of each of B lifts (``TemporalInference.step``)."""
        feats, per = self.features(batch)
        logits, state = self.fusion.step(feats, state)
        return scored(logits, per), state

    def initial_state(self, lifts: int) -> tuple[torch.Tensor, ...]:
        return self.fusion.initial_state(lifts)


class SensorFusionInference(Inference):
    """One net over the raw senses. ``shapes``: one sample's shape of each sense (an image's
    channels first), what a missing sense is fed in."""

    def __init__(self, net: nn.Module, senses: list[str], shapes: dict[str, tuple]) -> None:
        super().__init__()
        self.net, self.senses = net, sorted(senses)
        self.shapes = {m: tuple(shapes[m]) for m in self.senses}

    def inputs(self, batch: Batch) -> Batch:
        """Each sense's input, a missing one's (``missing_input``) where it is missing."""
        n = batch_length(batch, self.senses)
        inputs = {}
        for m in self.senses:
            missing = missing_input(n, self.shapes[m], _any_tensor(batch))
            inputs[m] = where_present(batch[m], batch, m, missing) if m in batch else missing
        return inputs

    def logits(self, batch: Batch) -> torch.Tensor:
        return self.net(self.inputs(batch))

    def sense_logits(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The logits and each sense head's (``SensorFusionNet.outputs``)."""
        return self.net.outputs(self.inputs(batch))

    def evaluate(self, batch: Batch) -> Evaluation:
        return scored(self.logits(batch))


class TemporalInference(SensorFusionInference):
    """A net over a lift's samples in time order (``nets.TemporalFusionNet``): each row's
    scores read its lift's rows up to it, so a lift's last row holds the verdict on the whole
    lift and any row the verdict so far. A batch without ``LIFT_KEY`` is one lift."""

    def logits(self, batch: Batch) -> torch.Tensor:
        return self.outputs(batch)[0]

    def outputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's scores (its verdict so far) and its own evidence, both logits (N, C)."""
        return self.net.outputs(self.inputs(batch), batch.get(LIFT_KEY))

    def step(
        self, batch: Batch, state: tuple[torch.Tensor, ...]
    ) -> tuple[Evaluation, tuple[torch.Tensor, ...]]:
        """One more sample of each of B lifts (``batch``, without ``LIFT_KEY``): the
        evaluation of its row, the same as ``evaluate``'s over its lift so far, and the state
        after it (``state``: ``initial_state``, then the last step's)."""
        logits, state = self.net.step(self.inputs(batch), state)
        return scored(logits), state

    def initial_state(self, lifts: int) -> tuple[torch.Tensor, ...]:
        return self.net.initial_state(lifts)

"""Decision fusion: votes over the unimodal nets' outputs. No parameters, no training. A vote
rule is one ``VoteRule`` subclass here, registered in ``VOTE_RULES`` by its name (the
``rule`` of a ``Vote`` strategy's yaml); nothing else switches on a rule."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import torch

# the rule of a lift's verdict owns what an abstention is (re-exported for the callers here)
from fillsense.verdicts import UNDECIDED as UNDECIDED
from fillsense.verdicts import prediction_name as prediction_name

log = logging.getLogger(__name__)


def _present(probs: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
    """The (senses, N, 1) weight of each sense's row: 1 where it is present, else 0."""
    if present is None:
        return torch.ones(*probs.shape[:2], 1, dtype=probs.dtype, device=probs.device)
    return present.to(probs.dtype)[..., None]


def _mean(x: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
    """The mean over senses of ``x`` (senses, N, C), of the senses present in each row."""
    if present is None:
        return x.mean(0)
    w = _present(x, present)
    return (x * w).sum(0) / w.sum(0)


def hard_vote(
    preds: torch.Tensor, num_classes: int, present: torch.Tensor | None = None
) -> torch.Tensor:
    """``preds`` (modalities, N) class indices -> (N,) winners; a tie for the most votes is
    UNDECIDED (the paper counts it as wrong). ``present`` (modalities, N) bool: only the
    senses present in a row vote."""
    ballots = torch.nn.functional.one_hot(preds, num_classes)
    if present is not None:
        ballots = ballots * present[..., None]
    votes = ballots.sum(0)  # (N, C)
    top = votes.max(dim=1).values
    winners = votes == top[:, None]
    decided = winners.sum(1) == 1
    return torch.where(decided, votes.argmax(1), torch.full_like(top, UNDECIDED))


def soft_vote(probs: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """``probs`` (modalities, N, C) -> (N,) argmax of the summed probabilities (of the
    senses ``present`` in each row)."""
    if present is not None:
        probs = probs * _present(probs, present)
    return probs.sum(0).argmax(1)


def class_prior(labels: np.ndarray, class_names: list[str]) -> torch.Tensor:
    """The product vote's prior: class frequencies of ``labels`` (the training split's) with
    one pseudo-count per class. The vote divides by the prior n-1 times, so a class with no
    training row must not get a prior near zero: it would win against confident senses."""
    counts = np.bincount(np.asarray(labels), minlength=len(class_names)).astype(np.float64)
    absent = [class_names[c] for c in np.flatnonzero(counts == 0)]
    if absent:
        log.warning(
            "class(es) %s have no training sample: the product vote's prior gives them one "
            "pseudo-count (add-one smoothing)",
            ", ".join(repr(n) for n in absent),
        )
    return torch.from_numpy((counts + 1) / (counts.sum() + len(class_names)))


def product_vote(
    probs: torch.Tensor, log_prior: torch.Tensor, present: torch.Tensor | None = None
) -> torch.Tensor:
    """``probs`` (modalities, N, C) calibrated posteriors p(c | x_m) -> (N, C) the fused
    posterior of senses that are independent given the class (a product of experts):
    p(c | x_1..x_n) ~ prod_m p(c | x_m) / p(c)^(n-1), normalised, over the n senses
    ``present`` in each row. With n = 1 it is that sense's own posterior, so a missing sense
    leaves the rule consistent."""
    logp = probs.clamp_min(1e-12).log()
    if present is None:
        n, evidence = probs.shape[0], logp.sum(0)
    else:
        w = _present(probs, present)  # (S, N, 1)
        n, evidence = w.sum(0), (logp * w).sum(0)
    log_post = evidence - (n - 1) * log_prior.to(probs.dtype)
    return log_post.log_softmax(-1).exp()


class VoteRule(ABC):
    """How the senses' class probabilities ``probs`` (senses, N, C) become one prediction
    (N,) and class scores (N, C). ``abstains``: its prediction can be UNDECIDED (counted
    wrong); ``probabilistic``: its scores are probabilities (calibration is measured), not
    vote shares; ``needs_prior``: it reads the training split's class prior."""

    name: ClassVar[str]
    abstains: ClassVar[bool] = False
    probabilistic: ClassVar[bool] = True
    needs_prior: ClassVar[bool] = False

    @abstractmethod
    def __call__(
        self,
        probs: torch.Tensor,
        log_prior: torch.Tensor | None,
        present: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(prediction, class scores), from the senses ``present`` (senses, N) in each row
        (None: all)."""


class HardVote(VoteRule):
    """One vote per sense; a tie for the most votes is undecided (the paper's)."""

    name, abstains, probabilistic = "hard", True, False

    def __call__(self, probs, log_prior, present=None):
        votes, c = probs.argmax(-1), probs.shape[-1]
        ballots = torch.nn.functional.one_hot(votes, c).to(probs.dtype)
        return hard_vote(votes, c, present), _mean(ballots, present)


class SoftVote(VoteRule):
    """The argmax of the summed probabilities (the paper's); scores: their mean."""

    name = "soft"

    def __call__(self, probs, log_prior, present=None):
        return soft_vote(probs, present), _mean(probs, present)


class ProductVote(VoteRule):
    """The posterior of senses independent given the class (``product_vote``)."""

    name, needs_prior = "product", True

    def __call__(self, probs, log_prior, present=None):
        scores = product_vote(probs, log_prior, present)
        return scores.argmax(-1), scores


VOTE_RULES: dict[str, type[VoteRule]] = {r.name: r for r in (HardVote, SoftVote, ProductVote)}

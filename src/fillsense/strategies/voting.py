"""Decision fusion: votes over the unimodal nets' outputs. No parameters, no training. A vote
rule is one ``VoteRule`` subclass here, registered in ``VOTE_RULES`` by its name (the
``rule`` of a ``Vote`` strategy's yaml); nothing else switches on a rule."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import torch

log = logging.getLogger(__name__)
UNDECIDED = -1


def prediction_name(pred: int, class_names: list[str]) -> str:
    """A prediction's class name, ``"undecided"`` for an abstention (counted as wrong: it
    equals no label)."""
    return "undecided" if pred == UNDECIDED else class_names[pred]


def hard_vote(preds: torch.Tensor, num_classes: int) -> torch.Tensor:
    """``preds`` (modalities, N) class indices -> (N,) winners; a tie for the most votes is
    UNDECIDED (the paper counts it as wrong)."""
    votes = torch.nn.functional.one_hot(preds, num_classes).sum(0)  # (N, C)
    top = votes.max(dim=1).values
    winners = votes == top[:, None]
    decided = winners.sum(1) == 1
    return torch.where(decided, votes.argmax(1), torch.full_like(top, UNDECIDED))


def soft_vote(probs: torch.Tensor) -> torch.Tensor:
    """``probs`` (modalities, N, C) -> (N,) argmax of the summed probabilities."""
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


def product_vote(probs: torch.Tensor, log_prior: torch.Tensor) -> torch.Tensor:
    """``probs`` (modalities, N, C) calibrated posteriors p(c | x_m) -> (N, C) the fused
    posterior of senses that are independent given the class (a product of experts):
    p(c | x_1..x_n) ~ prod_m p(c | x_m) / p(c)^(n-1), normalised. With n = 1 it is that
    sense's own posterior, so a missing sense leaves the rule consistent."""
    n = probs.shape[0]
    log_post = probs.clamp_min(1e-12).log().sum(0) - (n - 1) * log_prior.to(probs.dtype)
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
        self, probs: torch.Tensor, log_prior: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(prediction, class scores)."""


class HardVote(VoteRule):
    """One vote per sense; a tie for the most votes is undecided (the paper's)."""

    name, abstains, probabilistic = "hard", True, False

    def __call__(self, probs, log_prior):
        votes = probs.argmax(-1)
        c = probs.shape[-1]
        return hard_vote(votes, c), torch.nn.functional.one_hot(votes, c).float().mean(0)


class SoftVote(VoteRule):
    """The argmax of the summed probabilities (the paper's); scores: their mean."""

    name = "soft"

    def __call__(self, probs, log_prior):
        return soft_vote(probs), probs.mean(0)


class ProductVote(VoteRule):
    """The posterior of senses independent given the class (``product_vote``)."""

    name, needs_prior = "product", True

    def __call__(self, probs, log_prior):
        scores = product_vote(probs, log_prior)
        return scores.argmax(-1), scores


VOTE_RULES: dict[str, type[VoteRule]] = {r.name: r for r in (HardVote, SoftVote, ProductVote)}

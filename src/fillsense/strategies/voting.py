"""Decision fusion: votes over the unimodal nets' outputs. No parameters, no training."""

from __future__ import annotations

import logging

import numpy as np
import torch

log = logging.getLogger(__name__)
UNDECIDED = -1
VOTE_RULES = ("hard", "soft", "product")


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

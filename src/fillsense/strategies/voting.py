"""Decision fusion: votes over the unimodal nets' outputs. No parameters, no training."""

from __future__ import annotations

import torch

UNDECIDED = -1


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

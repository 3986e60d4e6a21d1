"""Stacking: the training inputs of a net on the unimodal nets' outputs (mid fusion), set by
the experiment-wide ``stacking`` group (conf/stacking/): in-sample (the paper) or out-of-fold
(``cross_fit``: each training row predicted by fold nets that never saw it)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from fillsense.formats.batch_keys import LIFT_KEY
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.unimodal_training import TrainedNets, predict_probs

METHODS = ("in_sample", "cross_fit")
EVALUATE_WITH = ("full", "fold_mean")
KNOB = "stacking.folds"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stacking:
    """``method``: in_sample | cross_fit; ``folds``: cross_fit's k; ``evaluate_with``: what a
    cross-fit fusion net is evaluated (and predicts) through: ``full`` (the unimodal nets of
    the whole training split) or ``fold_mean`` (the mean of the fold nets, the inputs it was
    trained on)."""

    method: str
    folds: int | None
    evaluate_with: str

    @classmethod
    def of(cls, cfg: DictConfig) -> Stacking:
        """The composed config's ``stacking`` group, checked."""
        node = cfg.get("stacking")
        if node is None:
            raise StrategyError(
                "the config has no stacking group (conf/stacking/): add `- stacking: "
                "cross_fit` to its defaults, as conf/train.yaml has"
            )
        given: dict[str, Any] = OmegaConf.to_container(node, resolve=True)
        if unknown := sorted(set(given) - {"method", "folds", "evaluate_with"}):
            raise StrategyError(
                f"stacking.{unknown[0]} is not a stacking setting (method, folds, evaluate_with)"
            )
        method, folds = given.get("method"), given.get("folds")
        evaluate_with = given.get("evaluate_with")
        if method not in METHODS:
            raise StrategyError(f"stacking.method must be one of {METHODS}, got {method!r}")
        if method == "cross_fit" and (
            not isinstance(folds, int) or isinstance(folds, bool) or folds < 2
        ):
            raise StrategyError(f"stacking.folds must be an integer >= 2, got {folds!r}")
        if evaluate_with not in EVALUATE_WITH:
            raise StrategyError(
                f"stacking.evaluate_with must be one of {EVALUATE_WITH}, got {evaluate_with!r}"
            )
        if evaluate_with == "fold_mean" and method != "cross_fit":
            raise StrategyError(
                "stacking.evaluate_with=fold_mean needs stacking.method=cross_fit (in_sample "
                f"trains no fold nets), got method={method!r}"
            )
        return cls(method, folds, evaluate_with)


class FeatureSet(torch.utils.data.Dataset):
    """Stacking features with their labels; ``lift``: each row's lift id, given to a batch
    as ``LIFT_KEY`` (temporal mid fusion's batches of whole lifts)."""

    def __init__(
        self, features: torch.Tensor, labels: torch.Tensor, lift: torch.Tensor | None = None
    ) -> None:
        self.features, self.labels, self.lift = features, labels, lift

    def __len__(self) -> int:
        return len(self.labels)

    def __getitems__(self, idx: list[int]) -> dict[str, torch.Tensor]:
        i = torch.as_tensor(idx)
        batch = {"features": self.features[i], "label": self.labels[i]}
        if self.lift is not None:
            batch[LIFT_KEY] = self.lift[i]
        return batch


class FoldMean(nn.Module):
    """The mean of k nets' class probabilities (as log-probabilities, so that a softmax
    gives the mean back): cross-fit mid fusion evaluated on the fold nets whose outputs it
    was trained on (``stacking.evaluate_with: fold_mean``)."""

    def __init__(self, nets: list[nn.Module]) -> None:
        super().__init__()
        self.nets = nn.ModuleList(nets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        probs = torch.stack([net(x).softmax(-1) for net in self.nets]).mean(0)
        return probs.clamp_min(1e-12).log()


def stacking_features(stacking: Stacking, nets: TrainedNets, senses: list[str]) -> torch.Tensor:
    """The fusion net's training inputs: the unimodal outputs on the training rows, in-sample
    or out-of-fold. Out of fold, a sense whose net was selected on k folds gives its
    selection's own out-of-fold probabilities (its folds, dealt once by the split's rule;
    ``stacking.folds`` is then not used for it, and no fold net is trained again); any other
    sense, and every sense under ``evaluate_with: fold_mean`` (which evaluates through the
    fold nets), gives those of ``stacking.folds`` fold nets (kept in ``nets``)."""
    dm = nets.dm
    rows = dm.train_rows
    if stacking.method == "in_sample":
        return torch.cat([predict_probs(nets.net(m), m, dm, rows) for m in senses], 1)
    k = stacking.folds
    feats = torch.zeros(len(rows), len(senses) * dm.num_classes)
    position = {int(r): i for i, r in enumerate(rows)}

    def at(some: np.ndarray) -> torch.Tensor:
        return torch.as_tensor([position[int(r)] for r in some])

    for j, m in enumerate(senses):
        cols = slice(j * dm.num_classes, (j + 1) * dm.num_classes)
        shared = nets.out_of_fold(m) if stacking.evaluate_with == "full" else None
        if shared is not None:
            held_out, probs = shared
            feats[at(held_out), cols] = probs
            log.info("cross-fit features of %s: its selection's out-of-fold probabilities", m)
            continue
        for held_out, net in zip(nets.folds(k, KNOB), nets.fold_nets(m, k, KNOB), strict=True):
            feats[at(held_out), cols] = predict_probs(net, m, dm, held_out)
    return feats

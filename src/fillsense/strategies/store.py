"""Trained unimodal nets, shared by every strategy of a seed (and by concurrent sweep jobs):
keyed by a hash of what determines them, trained once under a file lock, written atomically.

A store directory::

    <key>.pt, <key>.json, <key>.oof.pt   a net's weights, what made it and what its training
                                         selected, its selection folds' out-of-fold probabilities
    logs/<net>/                          each net's learning curves (TensorBoard), written by
                                         the run that trained it: a log root of their own
                                         (``tensorboard --logdir <store>/logs``), apart from
                                         the runs' (a sweep's jobs are the runs, not their nets)
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from fillsense.utils.atomic import file_lock
from fillsense.utils.atomic import write_text as atomic_write_text
from fillsense.utils.hashing import json_digest

log = logging.getLogger(__name__)

# What a stored file holds and how it was made; raise it when a change of the training code or
# of the stored format keeps the weights' shapes (so an old net would load without an error).
# 2: the json beside a net holds what its training selected; 3: a selected net's temperature is
# fitted on the inner logits at the kept net's epoch count (k-fold selection); 4: selection
# chooses the net's capacity too (``selected["net"]``), and falls back on data too small for it;
# 5: a net selected on k folds keeps its folds' out-of-fold probabilities (``<key>.oof.pt``)
STORE_FORMAT = 5
LOGS = "logs"  # a folder: the nets' learning curves, one folder each


def store_key(material: dict[str, Any]) -> str:
    return json_digest(material)[:20]


def versioned(material: dict[str, Any]) -> dict[str, Any]:
    """``material`` with the fillsense version and the store format: a net stored by other
    code is never reused."""
    import fillsense

    return {**material, "fillsense_version": fillsense.__version__, "store_format": STORE_FORMAT}


class ModelStore:
    def __init__(self, root: str | os.PathLike, log_curves: bool = False) -> None:
        """``log_curves``: the nets this store trains write their learning curves
        (TensorBoard, ``<root>/logs/<net>/``, ``log_dir``); False writes none."""
        self.root = Path(root)
        self.log_dir = self.root / LOGS if log_curves else None
        self.root.mkdir(parents=True, exist_ok=True)
        self.trained: list[str] = []
        self.reused: list[str] = []
        # each sense's net (builder config) as trained on the whole training split, the
        # capacity its selection chose: the run keeps it to rebuild that net (model.json)
        self.nets: dict[str, dict[str, Any]] = {}

    def path(self, key: str) -> Path:
        return self.root / f"{key}.pt"

    def out_of_fold_path(self, key: str) -> Path:
        return self.root / f"{key}.oof.pt"

    def out_of_fold(self, key: str) -> dict[str, torch.Tensor] | None:
        """The stored net ``key``'s selection folds' out-of-fold probabilities (``rows``: the
        cache rows, ``probs``: their class probabilities), or None where its training kept
        none."""
        path = self.out_of_fold_path(key)
        return torch.load(path, weights_only=True) if path.exists() else None

    def selected(self, key: str) -> dict[str, Any] | None:
        """What the training of the stored net ``key`` selected (its epochs, temperature), or
        None where it selected nothing (a fixed-epoch recipe)."""
        info = self.root / f"{key}.json"
        return json.loads(info.read_text()).get("selected") if info.exists() else None

    def get_or_train(
        self,
        key: str,
        material: dict[str, Any],
        build: Callable[[dict[str, Any] | None], nn.Module],
        train: Callable[[], tuple[nn.Module, dict[str, Any] | None, dict | None]],
    ) -> nn.Module:
        """The stored net ``key``, built by ``build(selected)`` (what its training selected,
        the net's capacity among it, decides its shape) and loaded; or ``train()``'s net, what
        it selected and its selection's out-of-fold probabilities (or None), stored. A second
        process asking for the same key waits on the lock and then reuses. The weights are
        written last: a key whose ``.pt`` exists is complete."""
        path = self.path(key)
        with file_lock(self.root / f"{key}.lock"):
            if path.exists():
                selected, state = self.selected(key), torch.load(path, weights_only=True)
                self.reused.append(key)
            else:
                log.info("training unimodal net %s (%s)", key, material.get("modality"))
                trained, selected, out_of_fold = train()
                state = trained.state_dict()
                if out_of_fold is not None:
                    oof = self.out_of_fold_path(key)
                    oof_tmp = oof.with_name(f".{oof.name}.{os.getpid()}.tmp")
                    torch.save(out_of_fold, oof_tmp)
                    os.replace(oof_tmp, oof)
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                torch.save(state, tmp)
                info = {**material, "selected": selected}
                atomic_write_text(
                    self.root / f"{key}.json", json.dumps(info, indent=1, default=str)
                )
                os.replace(tmp, path)
                self.trained.append(key)
        # The net as every run gets it, the one that trained it included: built afresh and
        # loaded with the stored weights, so that what follows (features, a fusion trained on
        # them) does not depend on whether the store held the net already.
        net = build(selected)
        net.load_state_dict(state)
        return net

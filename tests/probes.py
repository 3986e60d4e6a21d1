"""Probes planted into a run through its config (``+callbacks.<name>=...``), for tests that
look inside training: what each DDP rank trains on."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import lightning as L


class RowRecorder(L.Callback):
    """Writes ``<out>/rank<r>.json``: per epoch, the cache rows (``index``) of every training
    batch this rank saw, the rows counted (feature batches have no index), and the batches."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)
        self.epochs: dict[int, dict] = defaultdict(lambda: {"rows": [], "n_rows": 0, "batches": 0})

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        e = self.epochs[trainer.current_epoch]
        if "index" in batch:
            e["rows"] += batch["index"].tolist()
        e["n_rows"] += len(batch["label"])
        e["batches"] += 1

    def on_train_end(self, trainer, pl_module) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        info = {"world_size": trainer.world_size, "epochs": dict(self.epochs)}
        (self.out / f"rank{trainer.global_rank}.json").write_text(json.dumps(info))

"""Training overhead: steps/s of each strategy's LightningModule against a plain PyTorch loop
on the same net, batch size and batches, in the same process; and the share of the plain
loop's time spent waiting for data.

    python benchmarks/bench_train.py [--dataset DIR] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from torch.nn import functional as F

from fillsense.config import compose_config
from fillsense.data import build_datamodule

REPO = Path(__file__).resolve().parents[1]


def _plain(module, loader, epochs: int) -> tuple[float, int, float]:
    opt = module.configure_optimizers()
    steps, wait = 0, 0.0
    t0 = time.perf_counter()
    for _ in range(epochs):
        it = iter(loader)
        while True:
            tw = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                break
            wait += time.perf_counter() - tw
            loss = F.cross_entropy(
                module(batch)
                if not hasattr(module, "fusion")
                else module.fusion(batch["features"]),
                batch["label"],
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
    return time.perf_counter() - t0, steps, wait


def _lightning(module, loader, epochs: int) -> tuple[float, int]:
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=epochs,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=loader)
    return time.perf_counter() - t0, trainer.global_step


def main() -> None:
    from fillsense.strategies.build import FeatureSet, _identity
    from fillsense.strategies.modules import MidFusionModule, SensorFusionModule, UnimodalModule

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "train.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    tmp = Path(tempfile.mkdtemp())
    data = {"dataset_dir": str(args.dataset), "cache_dir": str(REPO / "data" / "cache")}
    cfg = compose_config(
        "train",
        [
            "strategy=sensor_fusion",
            f"store_dir={tmp / 'store'}",
            *[f"data.{k}={v}" for k, v in data.items()],
        ],
    )
    dm = build_datamodule(cfg.data)
    dm.prepare_data()
    dm.setup()
    rows = dm.train_rows
    nc = dm.num_classes

    def unimodal(m):
        net = instantiate(
            cfg.unimodal[m].net,
            **({"image_size": dm.dims[m][0]} if m == "vision" else {"in_dim": dm.dims[m][0]}),
            num_classes=nc,
        )
        return UnimodalModule(net=net, modality=m, optimizer=instantiate(cfg.unimodal[m].optimizer))

    def sensor():
        net = instantiate(cfg.strategy.net, dims=dm.dims, num_classes=nc)
        return SensorFusionModule(
            net=net, modalities=list(dm.dims), optimizer=instantiate(cfg.strategy.optimizer)
        )

    def mid():
        fusion = instantiate(
            {"_target_": "fillsense.nets.build_mlp", "hidden": [100, 100, 100, 100]},
            in_dim=3 * nc,
            num_classes=nc,
        )
        return MidFusionModule(nets={}, fusion=fusion, optimizer=torch.optim.Adam)

    feats = FeatureSet(torch.rand(len(rows), 3 * nc), torch.from_numpy(dm.labels[rows]))
    feat_loader = torch.utils.data.DataLoader(
        feats,
        batch_sampler=torch.utils.data.BatchSampler(
            torch.utils.data.RandomSampler(feats), 5, False
        ),
        collate_fn=_identity,
    )
    cases = [
        (
            "tactile MLP, batch 32",
            lambda: unimodal("tactile"),
            dm.loader(rows, True, 32, ["tactile"]),
            10,
        ),
        (
            "proprio MLP, batch 32",
            lambda: unimodal("proprio"),
            dm.loader(rows, True, 32, ["proprio"]),
            10,
        ),
        (
            "vision CNN 64 px, batch 32",
            lambda: unimodal("vision"),
            dm.loader(rows, True, 32, ["vision"]),
            2,
        ),
        ("sensor fusion, batch 32", sensor, dm.loader(rows, True, 32), 2),
        ("mid fusion MLP, batch 5", mid, feat_loader, 5),
    ]
    results = []
    print(
        f"{'training benchmark (steps/s)':<34}{'Lightning':>11}{'plain':>9}{'ratio':>7}"
        f"{'data wait':>11}"
    )
    for name, build, loader, epochs in cases:
        L.seed_everything(0, verbose=False)
        tp, steps_p, wait = _plain(build(), loader, epochs)
        L.seed_everything(0, verbose=False)
        tl, steps_l = _lightning(build(), loader, epochs)
        r = {
            "case": name,
            "lightning_steps_s": steps_l / tl,
            "plain_steps_s": steps_p / tp,
            "ratio": (steps_l / tl) / (steps_p / tp),
            "data_wait_share": wait / tp,
        }
        results.append(r)
        print(
            f"{name:<34}{r['lightning_steps_s']:>11.0f}{r['plain_steps_s']:>9.0f}"
            f"{r['ratio']:>7.2f}{r['data_wait_share']:>10.0%}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

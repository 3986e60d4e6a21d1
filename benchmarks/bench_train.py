"""Training overhead: steps/s of each strategy's LightningModule against a plain PyTorch loop
on the same net, batch size and batches, in the same process (best of 5 alternating
repeats); and the share of the plain loop's time spent waiting for data.

    python benchmarks/bench_train.py [--dataset DIR] [--cache DIR] [--out results.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from torch.nn import functional as F

from fillsense.data import build_datamodule
from fillsense.utils.compose import compose_config

REPO = Path(__file__).resolve().parents[1]
REPEATS = 5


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
            loss = F.cross_entropy(module.train_logits(batch), batch["label"])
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
    from fillsense.data import identity_collate
    from fillsense.data.datamodule import EpochShuffle
    from fillsense.strategies.inference import (
        MidFusionInference,
        SensorFusionInference,
        UnimodalInference,
    )
    from fillsense.strategies.modules import Classifier, MidFusionModule
    from fillsense.strategies.recipes import net_inputs, sample_shape
    from fillsense.strategies.stacking import FeatureSet

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    ap.add_argument("--cache", type=Path, default=REPO / "data" / "cache")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "train.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    tmp = Path(tempfile.mkdtemp())
    data = {"dataset_dir": str(args.dataset), "cache_dir": str(args.cache)}
    cfg = compose_config(
        "train",
        [
            "strategy=sensor_fusion",
            "unimodal=paper",  # the nets, optimizer and batch sizes of docs/benchmarks.md's table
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
            **net_inputs(dm.config.sense_type(m), dm.dims[m]),
            num_classes=nc,
        )
        return Classifier(
            UnimodalInference(net, m),
            optimizer=instantiate(cfg.unimodal[m].optimizer),
            step_rows=int(cfg.unimodal[m].batch_size),
        )

    def sensor():
        net = instantiate(
            cfg.strategy.net,
            dims=dm.dims,
            images=[m for m in dm.dims if dm.config.sense_type(m) == "image"],
            num_classes=nc,
        )
        shapes = {m: sample_shape(dm.config.sense_type(m), dm.dims[m]) for m in dm.dims}
        return Classifier(
            SensorFusionInference(net, list(dm.dims), shapes),
            optimizer=instantiate(cfg.strategy.optimizer),
            step_rows=int(cfg.strategy.batch_size),
        )

    mid_cfg = compose_config("train", ["strategy=mid_fusion"]).strategy

    def mid():
        fusion = instantiate(mid_cfg.net, in_dim=3 * nc, num_classes=nc)
        return MidFusionModule(
            MidFusionInference({}, fusion, nc),
            optimizer=instantiate(mid_cfg.optimizer),
            step_rows=int(mid_cfg.batch_size),
        )

    feats = FeatureSet(torch.rand(len(rows), 3 * nc), torch.from_numpy(dm.labels[rows]))

    def feat_loader(batch: int):
        return torch.utils.data.DataLoader(
            feats,
            batch_sampler=torch.utils.data.BatchSampler(EpochShuffle(len(feats), 0), batch, False),
            collate_fn=identity_collate,
        )

    def loaders(batch: int, per_read: int, modalities=None):
        """The plain loop's batches, and the same rows read per_read batches at a time, as
        the strategies train (conf: batches_per_read)."""
        return (
            dm.loader(rows, True, batch, modalities),
            dm.loader(rows, True, batch * per_read, modalities),
        )

    u = {
        m: (int(cfg.unimodal[m].batch_size), int(cfg.unimodal[m].batches_per_read)) for m in dm.dims
    }
    s_bs, s_read = int(cfg.strategy.batch_size), int(cfg.strategy.batches_per_read)
    m_bs, m_read = int(mid_cfg.batch_size), int(mid_cfg.batches_per_read)
    cases = [
        (
            "tactile MLP",
            u["tactile"],
            lambda: unimodal("tactile"),
            loaders(*u["tactile"], ["tactile"]),
            10,
        ),
        (
            "proprio MLP",
            u["proprio"],
            lambda: unimodal("proprio"),
            loaders(*u["proprio"], ["proprio"]),
            10,
        ),
        (
            f"vision CNN {dm.dims['vision'][0]} px",
            u["vision"],
            lambda: unimodal("vision"),
            loaders(*u["vision"], ["vision"]),
            3,
        ),
        ("sensor fusion", (s_bs, s_read), sensor, loaders(s_bs, s_read), 3),
        ("mid fusion MLP", (m_bs, m_read), mid, (feat_loader(m_bs), feat_loader(m_bs * m_read)), 5),
    ]
    results = []
    print(
        f"{'training benchmark (steps/s)':<44}{'Lightning':>11}{'plain':>9}{'ratio':>7}"
        f"{'1 per read':>12}{'data wait':>11}"
    )
    for label, (batch, per_read), build, (plain_loader, read_loader), epochs in cases:
        name = f"{label}, batch {batch} x {per_read} per read"
        # a few untimed steps first, so that neither run pays for first-call set-up
        # (allocator, oneDNN kernel choice) that the other then skips
        _plain(build(), list(itertools.islice(plain_loader, 5)), 1)
        # Alternating repeats, best of each: noise on a shared machine only ever adds time.
        tp = tl = t1 = float("inf")
        for _ in range(REPEATS):
            L.seed_everything(0, verbose=False)
            t, steps_p, w = _plain(build(), plain_loader, epochs)
            if t < tp:
                tp, wait = t, w
            L.seed_everything(0, verbose=False)
            t, steps_l = _lightning(build(), read_loader, epochs)
            assert steps_l == steps_p, (name, steps_l, steps_p)  # the same optimizer steps
            tl = min(tl, t)
            if per_read > 1:
                t1 = min(t1, _lightning(build(), plain_loader, epochs)[0])
        t1 = t1 if per_read > 1 else tl
        r = {
            "case": name,
            "lightning_steps_s": steps_l / tl,
            "plain_steps_s": steps_p / tp,
            "ratio": (steps_l / tl) / (steps_p / tp),
            "ratio_one_batch_per_read": tp / t1,
            "data_wait_share": wait / tp,
        }
        results.append(r)
        print(
            f"{name:<44}{r['lightning_steps_s']:>11.0f}{r['plain_steps_s']:>9.0f}"
            f"{r['ratio']:>7.2f}{r['ratio_one_batch_per_read']:>12.2f}{r['data_wait_share']:>10.0%}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

"""The paper's whole experiment at the paper's size: simulate ``scale=paper`` (kept when it is
there), ingest at 256 px, run ``experiment=paper`` (7 strategies x 10 seeds) and its report,
with the wall time of each stage; the vision CNN's training images/s through the strategies'
LightningModule and loader against a bare PyTorch loop over device-resident tensors of the
same net, batch and precision, in the same process (the ratio); GPU utilisation and peak
memory while the sweep runs. Without a GPU it runs at ``--seeds 1 --image-size 64`` (unless
given) and says so.

    python benchmarks/bench_paper.py [--dataset DIR] [--seeds N] [--image-size PX] [--jobs N]
        [--episodes-per-class N] [--device-cache auto|on|off] [--out results.json]

On a GPU the sweep runs with ``trainer=gpu channels_last=true data.device_cache=auto`` and
``--jobs`` (default 4) jobs sharing the card. ``--episodes-per-class`` simulates a fraction
of the paper's 15 recordings per class (a CPU-sized run; a dataset simulated with another
number is an error, not a silent reuse).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from torch.nn import functional as F

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "outputs" / "bench" / "paper"
REPEATS = 2
SMI_QUERY = ["--query-gpu=utilization.gpu,memory.used", "--format=csv,noheader,nounits"]


def has_gpu() -> bool:
    return torch.cuda.is_available()


def run_stage(name: str, args: list[str], log_dir: Path) -> float:
    """``python -m <args>`` from the checkout, its output kept in ``log_dir/<name>.log``;
    the wall time in seconds (start-up included, as a user waits for it)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    (log_dir / f"{name}.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        sys.exit(f"bench_paper: {name} failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    return seconds


def parse_smi(lines: list[str]) -> dict[str, float] | None:
    """nvidia-smi's ``utilization.gpu, memory.used`` samples (csv, no units; GPU 0, the one
    the jobs share) to the mean utilisation, the share of samples above 50 % and the peak
    memory in use (MiB, every process on the card)."""
    util, mem = [], []
    for line in lines:
        parts = [p.strip() for p in line.split(",")]
        if len(parts) >= 2 and parts[0].isdigit() and parts[1].isdigit():
            util.append(float(parts[0]))
            mem.append(float(parts[1]))
    if not util:
        return None
    return {
        "utilisation_mean_pct": float(np.mean(util)),
        "busy_share": float(np.mean(np.array(util) > 50)),
        "memory_peak_mib": float(max(mem)),
        "samples": len(util),
    }


class GpuMonitor:
    """nvidia-smi sampled every ``period_ms`` while the block runs; ``summary`` is None
    without a GPU (or without nvidia-smi)."""

    def __init__(self, period_ms: int = 500) -> None:
        self.period_ms = period_ms
        self.lines: list[str] = []
        self.summary: dict[str, float] | None = None
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> GpuMonitor:
        if has_gpu() and shutil.which("nvidia-smi"):
            self._proc = subprocess.Popen(
                ["nvidia-smi", "--id=0", *SMI_QUERY, f"-lms={self.period_ms}"],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
            self._reader = threading.Thread(target=self._read, daemon=True)
            self._reader.start()
        return self

    def _read(self) -> None:
        for line in self._proc.stdout:
            self.lines.append(line)

    def __exit__(self, *exc) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait()
            self._reader.join(timeout=5)
            self.summary = parse_smi(self.lines)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _vision_net(ucfg, dm, channels_last: bool):
    from fillsense.nets import use_channels_last
    from fillsense.strategies.recipes import net_inputs

    L.seed_everything(0, verbose=False)
    net = instantiate(
        ucfg.net, **net_inputs("image", dm.dims["vision"]), num_classes=dm.num_classes
    )
    return use_channels_last(net) if channels_last else net


def lightning_seconds(dm, ucfg, trainer_kw: dict, channels_last: bool, epochs: int) -> float:
    """``epochs`` of the vision net through the strategies' Classifier, fed by the data
    module's loader (the device cache where it is on), as a sweep job trains it."""
    from fillsense.strategies.inference import UnimodalInference
    from fillsense.strategies.modules import Classifier

    module = Classifier(
        UnimodalInference(_vision_net(ucfg, dm, channels_last), "vision"),
        optimizer=instantiate(ucfg.optimizer),
        step_rows=int(ucfg.batch_size),
    )
    trainer = L.Trainer(
        **trainer_kw,
        devices=1,
        max_epochs=epochs,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    loader = dm.loader(
        dm.train_rows,
        True,
        int(ucfg.batch_size) * int(ucfg.batches_per_read),
        modalities=["vision"],
    )
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=loader)
    _sync(trainer.strategy.root_device)
    return time.perf_counter() - t0


def resident_inputs(dm, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The training split's normalised images and labels, on ``device`` once."""
    xs, ys = [], []
    for batch in dm.loader(dm.train_rows, False, 512, modalities=["vision"]):
        xs.append(batch["vision"].to(device))
        ys.append(batch["label"].to(device))
    return torch.cat(xs), torch.cat(ys)


def bare_seconds(
    ucfg,
    dm,
    inputs: tuple[torch.Tensor, torch.Tensor],
    bf16: bool,
    channels_last: bool,
    epochs: int,
    steps: int | None = None,
) -> float:
    """The same net, optimizer, batch size and precision in a bare loop over ``inputs`` (on
    the device already): a shuffle per epoch, batches sliced from it, nothing else.
    ``steps``: stop after that many (a warm-up)."""
    x, y = inputs
    net = _vision_net(ucfg, dm, channels_last).to(x.device)
    opt = instantiate(ucfg.optimizer)(net.parameters())
    bs, done = int(ucfg.batch_size), 0
    gen = torch.Generator(device=x.device).manual_seed(0)
    t0 = time.perf_counter()
    for _ in range(epochs):
        order = torch.randperm(len(y), device=x.device, generator=gen)
        for start in range(0, len(y), bs):
            idx = order[start : start + bs]
            with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
                loss = F.cross_entropy(net(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            done += 1
            if steps is not None and done >= steps:
                break
    _sync(x.device)
    return time.perf_counter() - t0


def cnn_throughput(
    dm, ucfg, accelerator: str, precision: str, channels_last: bool, epochs: int
) -> dict[str, float]:
    """Training images/s of the vision CNN: Lightning (the strategies' module and loader)
    against the bare loop, best of ``REPEATS`` alternating repeats each, after a few untimed
    steps; and the peak memory the process allocated on a GPU."""
    device = torch.device("cuda") if accelerator == "gpu" else torch.device("cpu")
    inputs = resident_inputs(dm, device)
    bf16 = precision.startswith("bf16")
    trainer_kw = {"accelerator": accelerator, "precision": precision}
    bare_seconds(ucfg, dm, inputs, bf16, channels_last, 1, steps=5)  # kernels, allocator
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t_light = t_bare = float("inf")
    for _ in range(REPEATS):
        t_bare = min(t_bare, bare_seconds(ucfg, dm, inputs, bf16, channels_last, epochs))
        t_light = min(t_light, lightning_seconds(dm, ucfg, trainer_kw, channels_last, epochs))
    images = len(dm.train_rows) * epochs
    out = {
        "images_per_epoch": len(dm.train_rows),
        "epochs": epochs,
        "lightning_images_s": images / t_light,
        "bare_images_s": images / t_bare,
        "ratio": t_bare / t_light,
    }
    if device.type == "cuda":
        out["peak_allocated_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "paper")
    ap.add_argument("--work", type=Path, default=WORK, help="cache, store, sweep, logs")
    ap.add_argument("--seeds", type=int, default=None, help="10 on a GPU, 1 without")
    ap.add_argument("--image-size", type=int, default=None, help="256 on a GPU, 64 without")
    ap.add_argument("--jobs", type=int, default=None, help="sweep jobs at once: 4 on a GPU, 1")
    ap.add_argument("--episodes-per-class", type=int, default=None, help="default: the 15")
    ap.add_argument("--sim-workers", type=int, default=2)
    ap.add_argument("--device-cache", choices=["auto", "on", "off"], default="auto")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "paper.json")
    args = ap.parse_args(argv)
    gpu = has_gpu()
    seeds = args.seeds or (10 if gpu else 1)
    size = args.image_size or (256 if gpu else 64)
    jobs = args.jobs or (4 if gpu else 1)
    if gpu:
        card = torch.cuda.get_device_name(0)
        print(f"bench_paper: on {card}: {seeds} seeds, {size} px, {jobs} jobs sharing it")
    else:
        card = None
        print(
            f"bench_paper: no GPU here: {seeds} seed(s) at {size} px, {jobs} job(s) at a time "
            "on the CPU; the GPU figures (utilisation, memory, the GPU's images/s) are not "
            "measured by this run"
        )
    work = args.work
    for stale in ("cache", "store", "sweep"):  # every stage measured from scratch
        shutil.rmtree(work / stale, ignore_errors=True)
    logs = work / "logs"
    sim = [
        "fillsense.simulate",
        "scale=paper",
        "skip_existing=true",
        f"out_dir={args.dataset}",
        f"workers={args.sim_workers}",
        f"hydra.run.dir={logs / 'simulate'}",
    ]
    if args.episodes_per_class:
        sim.append(f"scale.episodes_per_class={args.episodes_per_class}")
    ingested = [
        f"data.dataset_dir={args.dataset}",
        f"data.cache_dir={work / 'cache'}",
        f"data.preprocess.image_size={size}",
    ]
    data = [*ingested, f"data.device_cache={args.device_cache}"]
    on_gpu = ["trainer=gpu", "channels_last=true"] if gpu else []
    launcher = ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"] if jobs > 1 else []
    stages: dict[str, float] = {}
    stages["simulate"] = run_stage("simulate", sim, logs)
    stages["ingest"] = run_stage(
        "ingest", ["fillsense.ingest", *ingested, f"hydra.run.dir={logs / 'ingest'}"], logs
    )
    with GpuMonitor() as monitor:
        stages["train"] = run_stage(
            "train",
            [
                "fillsense.train",
                "-m",
                "experiment=paper",
                *data,
                *on_gpu,
                *launcher,
                f"hydra.sweeper.params.seed='range(0,{seeds})'",
                f"store_dir={work / 'store'}",
                f"hydra.sweep.dir={work / 'sweep'}",
            ],
            logs,
        )
    stages["report"] = run_stage("report", ["fillsense.report", str(work / "sweep")], logs)
    runs = len(list((work / "sweep").rglob("metrics.json")))

    from fillsense.data import build_datamodule
    from fillsense.utils.compose import compose_config

    cfg = compose_config("train", ["experiment=paper", *data, *on_gpu])
    dm = build_datamodule(cfg.data, load=["vision"])
    dm.prepare_data()
    dm.setup()
    ucfg = cfg.unimodal.vision
    cnn = cnn_throughput(
        dm,
        ucfg,
        str(cfg.trainer.accelerator),
        str(cfg.trainer.get("precision", "32-true")),
        bool(cfg.channels_last),
        int(ucfg.epochs),
    )
    res = {
        "card": card,
        "seeds": seeds,
        "image_size": size,
        "jobs": jobs,
        "device_cache": args.device_cache,
        "runs": runs,
        "stages_s": stages,
        "end_to_end_s": stages["ingest"] + stages["train"] + stages["report"],
        "cnn": cnn,
        "gpu_during_sweep": monitor.summary,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    where = card or "CPU (no GPU)"
    head = f"experiment=paper, {runs} runs, {size} px, on {where}"
    print(f"{head:<60}{'seconds':>10}")
    for name, seconds in stages.items():
        print(f"{'  ' + name:<60}{seconds:>10.1f}")
    print(f"{'  end to end, simulation excluded':<60}{res['end_to_end_s']:>10.1f}")
    head = f"vision CNN training, {cnn['epochs']} epochs x {cnn['images_per_epoch']} images"
    print(f"{head:<60}{'images/s':>10}")
    print(f"{'  Lightning (the strategies module, loader)':<60}{cnn['lightning_images_s']:>10.0f}")
    print(f"{'  bare PyTorch loop, device-resident tensors':<60}{cnn['bare_images_s']:>10.0f}")
    print(f"{'  ratio':<60}{cnn['ratio']:>10.2f}")
    if monitor.summary:
        s = monitor.summary
        print(f"{'GPU during the sweep: mean utilisation':<60}{s['utilisation_mean_pct']:>9.0f}%")
        print(f"{'  samples above 50 %':<60}{s['busy_share']:>10.0%}")
        print(f"{'  peak memory in use (all jobs)':<60}{s['memory_peak_mib']:>7.0f} MiB")
        print(f"{'  peak allocated by the CNN benchmark':<60}{cnn['peak_allocated_mib']:>7.0f} MiB")
    else:
        print("GPU utilisation and memory: not measured (no GPU)")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

"""``python -m fillsense.robustness RUN [RUN ...]``: validation accuracy as one sense is
corrupted at increasing levels, or missing (MultiBench-style robustness curves).

A RUN is a trained run directory or a sweep directory (every trained run below it; runs of
one strategy are averaged over seeds). Corruptions act on the normalised inputs: Gaussian
noise of ``level`` standard deviations, dropout of a ``level`` share of the values (set to
the training mean), and for every image sense blur (sigma ``level`` px), occlusion (a square of
``level`` x the image side) and brightness (pixels x (1 + level))."""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from fillsense.data import build_datamodule
from fillsense.data.normalise import denormalise, normalise
from fillsense.formats import run_files
from fillsense.formats.run_files import RunDirError
from fillsense.rundir.load import RunError, TrainedRun, load_run
from fillsense.rundir.scan import trained_runs, variants
from fillsense.utils.atomic import atomic_path

LEVELS = {
    "gaussian": [0.0, 0.25, 0.5, 1.0, 2.0],
    "dropout": [0.0, 0.25, 0.5, 0.75, 1.0],
    "blur": [0.0, 1.0, 2.0, 4.0],
    "occlusion": [0.0, 0.25, 0.5, 0.75],
    "brightness": [0.0, -0.5, 0.5, 1.0],
}
IMAGE_ONLY = ("blur", "occlusion", "brightness")


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = max(1, int(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-radius, radius + 1) / sigma) ** 2)
    k = (k / k.sum()).to(x.dtype)
    c = x.shape[1]
    x = F.conv2d(
        F.pad(x, (radius, radius, 0, 0), mode="replicate"),
        k.view(1, 1, 1, -1).repeat(c, 1, 1, 1),
        groups=c,
    )
    return F.conv2d(
        F.pad(x, (0, 0, radius, radius), mode="replicate"),
        k.view(1, 1, -1, 1).repeat(c, 1, 1, 1),
        groups=c,
    )


def corrupt(
    batch: dict, modality: str, corruption: str, level: float, norm, gen: torch.Generator
) -> dict:
    """A copy of ``batch`` with ``modality`` corrupted; level 0 changes nothing."""
    out = dict(batch)
    if corruption == "missing":
        out.pop(modality, None)
        return out
    x = batch[modality]
    if level == 0:
        return out
    if corruption == "gaussian":
        x = x + level * torch.randn(x.shape, generator=gen)
    elif corruption == "dropout":
        x = x * (torch.rand(x.shape, generator=gen) >= level)
    elif corruption == "blur":
        x = _blur(x, level)
    elif corruption == "occlusion":
        n, _, h, w = x.shape
        side = int(round(level * min(h, w)))
        x = x.clone()
        for i in range(n):
            y0 = int(torch.randint(0, h - side + 1, (1,), generator=gen))
            x0 = int(torch.randint(0, w - side + 1, (1,), generator=gen))
            x[i, :, y0 : y0 + side, x0 : x0 + side] = 0.0
    elif corruption == "brightness":
        mean, std = (torch.from_numpy(a) for a in norm[modality])
        pixels = denormalise(x, mean, std, image=True) * (1 + level)
        x = normalise(pixels.clamp(0, 255), mean, std, image=True)
    else:
        raise ValueError(f"unknown corruption {corruption!r}")
    out[modality] = x
    return out


def _datamodule(run: TrainedRun, extra: list[str]):
    load = sorted(set(run.modalities) | set(extra))
    # the trained module evaluates on the host: so do its batches, whatever the run trained with
    dm = build_datamodule(run.cfg.data, load=load, device_cache="off")
    dm.setup("validate")
    if dm.meta["key"] != run.info["cache"]:
        raise RunError(
            f"{run.path}: the data cache changed since training (now "
            f"{dm.meta['key']}, trained on {run.info['cache']}); re-ingest the "
            "same data or retrain"
        )
    return dm


def evaluate_run(run: TrainedRun, modalities: list[str], seed: int = 0) -> list[dict]:
    dm = _datamodule(run, modalities)
    batches = list(run.strategy.eval_loader(dm, dm.val_rows, batch_size=512))
    rows = []

    def accuracy(m: str, corruption: str, level: float) -> float:
        gen = torch.Generator().manual_seed(seed)
        right = total = 0
        with torch.no_grad():
            for b in batches:
                pred = run.module.evaluate(corrupt(b, m, corruption, level, dm.norm, gen)).pred
                right += int((pred == b["label"]).sum())  # an abstention equals no label
                total += len(pred)
        return right / total

    for m in modalities:
        for corruption, levels in LEVELS.items():
            if corruption in IMAGE_ONLY and dm.config.sense_type(m) != "image":
                continue
            for level in levels:
                rows.append(
                    {
                        "strategy": run.info["strategy"],
                        "modalities": "+".join(run.modalities),
                        "seed": int(run.cfg.seed),
                        "corrupted": m,
                        "corruption": corruption,
                        "level": level,
                        "accuracy": accuracy(m, corruption, level),
                    }
                )
        if len(run.modalities) > 1 or m not in run.modalities:
            rows.append(
                {
                    "strategy": run.info["strategy"],
                    "modalities": "+".join(run.modalities),
                    "seed": int(run.cfg.seed),
                    "corrupted": m,
                    "corruption": "missing",
                    "level": 1.0,
                    "accuracy": accuracy(m, "missing", 1.0),
                }
            )
    return rows


def _runs(paths: list[Path]) -> list[Path]:
    found = [run for p in paths for run in trained_runs(p)]
    if not found:
        raise RunError(f"no trained run ({run_files.MODEL}) in {[str(p) for p in paths]}")
    return found


def run_variants(paths: list[Path]) -> dict[Path, str]:
    """Each run's variant as the report groups it (what differs between the runs' configs
    besides strategy, senses and seed, split included), from their metrics.json."""
    ms = []
    for p in paths:
        if (p / run_files.METRICS).exists():
            try:
                m = run_files.read_metrics(p)
            except RunDirError as e:
                raise RunError(str(e)) from None
            m["run_dir"] = str(p)
            ms.append(m)
    found = variants(ms) if ms else {}
    return {p: found.get(str(p), "") for p in paths}


def pooled(rows: list[dict]) -> dict[tuple, list[float]]:
    """Accuracies pooled over seeds only: one curve per strategy, its senses and variant,
    corrupted sense, corruption and level (soft vote over two senses is not three's)."""
    out: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        key = (r["strategy"], r["modalities"], r.get("variant", ""), r["corrupted"])
        out[(*key, r["corruption"], r["level"])].append(r["accuracy"])
    return out


def _curve_label(strategy: str, modalities: str, variant: str, corrupted: str) -> str:
    return f"{strategy} ({modalities}" + (f"; {variant}" if variant else "") + f"): {corrupted}"


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    corruptions = [k for k in LEVELS if any(r["corruption"] == k for r in rows)]
    fig, axes = plt.subplots(
        1, len(corruptions), figsize=(4 * len(corruptions), 3.6), squeeze=False
    )
    curves = defaultdict(dict)
    for (*who, corruption, level), accs in pooled(rows).items():
        if corruption != "missing":
            curves[(corruption, *who)][level] = accs
    for ax, corruption in zip(axes[0], corruptions, strict=True):
        for (k, *who), pts in sorted(curves.items()):
            if k != corruption:
                continue
            levels = sorted(pts)
            ax.plot(
                levels,
                [100 * np.mean(pts[x]) for x in levels],
                marker="o",
                label=_curve_label(*who),
            )
        ax.set_title(corruption)
        ax.set_xlabel("level")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("validation accuracy %")
    labels: dict[str, object] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            labels.setdefault(label, handle)
    # one colour per strategy and sense across all panels
    colours = {lab: plt.get_cmap("tab20")(i % 20) for i, lab in enumerate(sorted(labels))}
    for ax in axes[0]:
        for line in ax.get_lines():
            line.set_color(colours[line.get_label()])
    fig.legend(
        [labels[k] for k in sorted(labels)],
        sorted(labels),
        fontsize=7,
        loc="center left",
        bbox_to_anchor=(1.0, 0.5),
    )
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.robustness", description=__doc__)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--corrupt", help="comma list of senses to corrupt (default: each run's)")
    ap.add_argument("--out", type=Path, help="output folder (default: the first RUN)")
    args = ap.parse_args(argv)
    try:
        rows = []
        paths = _runs(args.runs)
        variant = run_variants(paths)
        for path in paths:
            run = load_run(path)
            mods = args.corrupt.split(",") if args.corrupt else run.modalities
            rows += [{**r, "variant": variant[path]} for r in evaluate_run(run, mods)]
    except RunError as e:
        print(f"fillsense.robustness: error: {e}", file=sys.stderr)
        return 2
    out = args.out or args.runs[0]
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "robustness.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(rows, out / "robustness.png")
    print(
        f"{'strategy':<15}{'senses':<24}{'corrupted':<10}{'corruption':<12}{'level':>7}"
        f"{'accuracy %':>12}  variant"
    )
    for (s, mods, var, m, k, level), accs in pooled(rows).items():
        print(
            f"{s:<15}{mods:<24}{m:<10}{k:<12}{level:>7g}{100 * np.mean(accs):>12.1f}  {var or '-'}"
        )
    print(f"\nwritten: {out / 'robustness.csv'}, {out / 'robustness.png'}")
    return 0

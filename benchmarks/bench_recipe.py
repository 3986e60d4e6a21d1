"""The cost of the default recipe (``unimodal=selected``: model selection over 3 folds and
capacities, calibration, refit) against the paper's (``unimodal=paper``: fixed epochs), in
the same process: the wall time of training each unimodal net and a cross-fit mid fusion.

    python benchmarks/bench_recipe.py [--dataset DIR] [--cache DIR] [--out results.json]
                                      [--repeats N]

Seed 0, lifts held out, the default data config at its 64 px, 2-fold cross-fit stacking
(make demo's). Each recipe gets its own empty model store, and the strategies run in this
order: vision, tactile, proprio, then mid fusion. So mid fusion's time is its own fold nets
(none under the default recipe: it stacks its selection's out-of-fold probabilities) and
fusion net, with the full-split unimodal nets already stored, as in a sweep. The ratio is
the default recipe's time over the paper recipe's.

A second of an MLP's training moves by a fifth from one run to the next on a shared
machine, so the MLPs and mid fusion are timed ``--repeats`` times (default 3), the two
recipes alternating which goes first, each repeat in a fresh store (mid fusion in a copy of
the first repeat's, which holds its unimodal nets), and the best time of each is taken; the
CNNs (a minute of arithmetic, steadier) once.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STRATEGIES = ("vision", "tactile", "proprio", "mid_fusion")
RECIPES = ("paper", "selected")


def main() -> None:
    from fillsense.apps.train import run
    from fillsense.utils.compose import compose_config

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "outputs/bench/demo/data/simulated/demo")
    ap.add_argument("--cache", type=Path, default=REPO / "outputs/bench/demo/data/cache")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "recipe.json")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    seconds: dict[str, dict[str, float]] = {r: {} for r in RECIPES}
    accuracy: dict[str, dict[str, float]] = {r: {} for r in RECIPES}

    def timed(recipe: str, strategy: str, tmp: Path, store: Path, tag: str) -> None:
        cfg = compose_config(
            "train",
            [
                f"strategy={strategy}",
                f"unimodal={recipe}",
                f"data.dataset_dir={args.dataset}",
                f"data.cache_dir={args.cache}",
                f"store_dir={store}",
                "data.split.method=recording",
                "stacking.folds=2",
                "seed=0",
            ],
        )
        t0 = time.perf_counter()
        result = run(cfg, tmp / recipe / f"{strategy}_{tag}")
        took = time.perf_counter() - t0
        best = seconds[recipe].get(strategy, float("inf"))
        seconds[recipe][strategy] = min(best, took)
        accuracy[recipe][strategy] = float(result["accuracy"])  # the same every repeat
        print(f"trained {strategy} ({recipe}, {tag}) in {took:.1f} s", flush=True)

    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        for repeat in range(max(1, args.repeats)):
            # the recipes alternate which goes first: neither always meets a warmer machine
            order = RECIPES if repeat % 2 == 0 else RECIPES[::-1]
            for strategy in STRATEGIES:
                if strategy == "vision" and repeat:
                    continue
                for recipe in order:
                    first = tmp / recipe / "store"
                    store = tmp / recipe / f"store{repeat}" if repeat else first
                    if strategy == "mid_fusion":
                        # a copy of the first store, holding the full-split nets mid fusion
                        # stacks and none of the fold nets it trains
                        store = tmp / recipe / f"mid{repeat}"
                        shutil.copytree(first, store, ignore=shutil.ignore_patterns("*.lock"))
                    timed(recipe, strategy, tmp, store, f"r{repeat}")
    res = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "seconds": seconds,
        "accuracy": accuracy,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(
        f"{'recipe cost, s (seed 0, lifts held out)':<44}{'default':>10}{'paper':>10}{'ratio':>8}"
    )
    for strategy in STRATEGIES:
        d, p = seconds["selected"][strategy], seconds["paper"][strategy]
        print(f"{strategy:<44}{d:>10.1f}{p:>10.1f}{d / p:>8.2f}")
    d, p = (sum(seconds[r].values()) for r in ("selected", "paper"))
    print(f"{'all four':<44}{d:>10.1f}{p:>10.1f}{d / p:>8.2f}")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()

"""The one scan of a sweep (a folder of run directories, at any depth) and how its runs group.

Finished runs (their metrics.json), failed ones (FAILED.txt), jobs with neither (killed, or
still running), and the trained runs that predict and robustness load (model.json); the
runs grouped by strategy, senses, variant (whatever else differs between their configs)
and split, pooled over seeds: the report's tables, predict's note on a picked run's group,
robustness's curves. Torch-free: it reads files only (a sweep copied off a cluster)."""

from __future__ import annotations

import functools
import json
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from fillsense.formats import run_files
from fillsense.formats.legacy_keys import added_value, old_names
from fillsense.utils.paths import CONF_DIR

# What a metrics.json holds to be a run's.
RUN_KEYS = ("strategy", "modalities", "seed", "accuracy", "class_names")
# A run's split, in its flat config: the method, and the manifest column held out whole.
SPLIT_KEY = "data.split.method"
GROUP_KEY = "data.split.group"
# Pooled (seeds, the folds of k-fold cross-validation), a column of their own (the senses, the
# split: its method, grouping and number of folds, ``RunSplit``), or a name that changes no
# result (the experiment's: sweeps pooled into one report, make demo's beside unseen's): never
# a variant.
NOT_VARIANTS = (
    "seed",
    "modalities",
    SPLIT_KEY,
    GROUP_KEY,
    "data.split.fold",
    "data.split.folds",
    "experiment_name",
)

# --- the scan -------------------------------------------------------------------------------


def run_dirs(root: Path, marker: str) -> list[Path]:
    """The directories at or below ``root`` that hold the file ``marker`` (a name of
    ``formats.run_files``), in the order of the markers' paths."""
    return [p.parent for p in sorted(Path(root).rglob(marker))]


def finished_runs(sweep: Path) -> list[dict[str, Any]]:
    """The finished runs below ``sweep``: each one's metrics.json, with its ``run_dir``
    (relative to ``sweep``, "." for the sweep itself) and ``path``. RunDirError where a
    metrics.json is not a run's (lacks ``RUN_KEYS``)."""
    sweep = Path(sweep)
    runs = []
    for d in run_dirs(sweep, run_files.METRICS):
        m = run_files.read_metrics(d, required=RUN_KEYS)
        m["run_dir"] = str(d.relative_to(sweep))
        m["path"] = d
        runs.append(m)
    return runs


def failed_runs(sweep: Path) -> list[dict[str, str]]:
    """The failed runs below ``sweep`` (a failure marker and no result): ``run_dir`` and
    ``error``, the marker's last line."""
    sweep = Path(sweep)
    return [
        {"run_dir": str(d.relative_to(sweep)), "error": run_files.failure(d)}
        for d in run_dirs(sweep, run_files.FAILURE_MARKER)
        if not (d / run_files.METRICS).exists()
    ]


def collect(sweep: Path) -> tuple[list[dict[str, Any]], list[dict[str, str]]]:
    """The finished runs below ``sweep`` and the failed ones."""
    return finished_runs(sweep), failed_runs(sweep)


def missing_runs(sweep: Path) -> list[str]:
    """Run directories (Hydra's ``.hydra/``, or a started run's split.json) with neither
    metrics.json nor FAILED.txt: killed without a marker, or still running."""
    sweep = Path(sweep)
    dirs = {p.parent for p in sweep.rglob(run_files.HYDRA) if p.is_dir()}
    dirs |= set(run_dirs(sweep, run_files.SPLIT))
    return sorted(
        str(d.relative_to(sweep)) or "."
        for d in dirs
        if not (d / run_files.METRICS).exists() and not (d / run_files.FAILURE_MARKER).exists()
    )


def trained_runs(path: Path) -> list[Path]:
    """``path`` itself where it is a trained run (holds model.json), else the trained runs
    below it, by path: what robustness evaluates (``rundir.load.load_run`` loads each)."""
    path = Path(path)
    if (path / run_files.MODEL).exists():
        return [path]
    return sorted(run_dirs(path, run_files.MODEL))


def finished_trained_runs(sweep: Path, strategy: str | None = None) -> list[tuple[Path, dict]]:
    """The trained runs below ``sweep`` that finished (of ``strategy``, where given), each
    with its metrics.json (as it is: predict picks by accuracy and split), in the order of
    their metrics.json's paths."""
    runs = []
    for d in run_dirs(sweep, run_files.METRICS):
        if not (d / run_files.MODEL).exists():
            continue
        info = run_files.read_metrics(d)
        if not strategy or info.get("strategy") == strategy:
            runs.append((d, info))
    return runs


# --- the grouping ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSplit:
    """A run's split as its fields hold it: the method (``data.split.method``), the manifest
    column the method ``group`` holds out whole (``data.split.group``; None for any other
    method) and k under k-fold cross-validation (None without)."""

    method: str
    group: str | None = None
    folds: int | None = None

    @property
    def name(self) -> str:
        """The split's name, as the report groups by it and table.csv writes it: ``sample``,
        ``recording``, ``group=<column>``, with its folds (``recording, 5 folds``). Made from
        the fields, never read back: the fields are what the report asks."""
        base = f"group={self.group}" if self.method == "group" else self.method
        return base + (f", {self.folds} folds" if self.folds else "")


def run_split(m: dict) -> RunSplit:
    """A run's split (metrics.json ``m``): the method and group of its flat config, and its
    ``folds``. A run older than the config in metrics.json holds only ``split``, the split's
    name without its folds (sample, recording, group=<column>): read from it, the one place
    a split's name is parsed (a fallback for those files only)."""
    flat = m.get("config") or {}
    folds = m.get("folds") or None
    if SPLIT_KEY in flat:
        method = str(flat[SPLIT_KEY])
        return RunSplit(method, flat.get(GROUP_KEY) if method == "group" else None, folds)
    method, _, group = str(m.get("split")).partition("=")
    return RunSplit(method, group or None, folds)


def lifts_held_out(m: dict) -> bool:
    """Whether a run's split held its lifts whole (older runs: the recording split)."""
    return bool(m.get("lifts_held_out", run_split(m).method == "recording"))


def run_fold(m: dict) -> int | None:
    """A run's fold under k-fold cross-validation, None without."""
    return m.get("fold") if m.get("folds") else None


def run_config(m: dict) -> dict[str, Any]:
    """A run's config by dotted key (metrics.json's ``config``; older runs have none)."""
    return dict(m.get("config") or {})


_ABSENT = object()


def config_value(flat: dict[str, Any], key: str, default: Any = None) -> Any:
    """``key`` of a run's config (``run_config``), under its old name (``legacy_keys``)
    where the run predates the new one; ``default`` where it has neither."""
    for name in (key, *old_names(key)):
        if name in flat:
            return flat[name]
    return default


def setting(flat: dict[str, Any], key: str) -> Any:
    """``key`` of a run's config as it ran: under an old name (``legacy_keys.RENAMED_KEYS``),
    or the value a run older than the key ran under (``legacy_keys.ADDED_KEYS``); None where
    the kind lacks it."""
    return config_value(flat, key, added_value(key))


def config_matches(flat: dict[str, Any], when: dict[str, Any]) -> bool:
    """Whether a run's config has every value of ``when`` (dotted key -> value); a key the
    run lacks (under any of its names) matches nothing."""
    return all(config_value(flat, k, _ABSENT) == v for k, v in when.items())


def _value(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v, sort_keys=True)


def _follows_seed(seeds: list[int], values: list[str]) -> bool:
    """Whether a key's value is one-to-one with the seed (``data.seed: ${seed}``): it differs
    because the seed does, and is pooled with it."""
    pairs = set(zip(seeds, values, strict=True))
    return len(pairs) > 1 and len(pairs) == len(set(seeds)) == len(set(values))


def variant_keys(runs: list[dict]) -> dict[str, list[str]]:
    """Per strategy, the config keys whose values differ between its runs (split method,
    stacking, image size, ...), less the seed and what follows it one-to-one: runs that
    differ in any of them are never pooled."""
    by_strategy: dict[str, list[dict]] = defaultdict(list)
    for m in runs:
        by_strategy[m["strategy"]].append(m)
    out = {}
    for strategy, ms in by_strategy.items():
        flats = [run_config(m) for m in ms]
        seeds = [int(m["seed"]) for m in ms]
        keys = sorted(set().union(*flats) - set(NOT_VARIANTS))
        out[strategy] = [
            k
            for k in keys
            if len(set(values := [_value(setting(f, k)) for f in flats])) > 1
            and not _follows_seed(seeds, values)
        ]
    return out


def variants(runs: list[dict], keys: dict[str, list[str]] | None = None) -> dict[str, str]:
    """Each run's variant (``run_dir`` -> ``"stacking.method=in_sample"``, "" where nothing
    varies): what the report, and robustness, group by besides strategy, senses and split
    (``keys``: ``variant_keys(runs)``, where the caller has them)."""
    keys = variant_keys(runs) if keys is None else keys
    return {
        m["run_dir"]: ", ".join(
            f"{k}={_value(setting(run_config(m), k))}" for k in keys[m["strategy"]]
        )
        for m in runs
    }


def senses_vary(runs: list[dict]) -> bool:
    """Whether some strategy ran on several sets of senses (``strategy=unimodal`` on each
    sense, a fusion over subsets): then every table keeps the senses apart."""
    by_strategy = defaultdict(set)
    for m in runs:
        by_strategy[m["strategy"]].add(tuple(m["modalities"]))
    return any(len(v) > 1 for v in by_strategy.values())


def group_key(m: dict, variant: dict[str, str], vary: bool) -> tuple[str, str, str, str]:
    """A run's group in every table: strategy, senses (where they vary), variant, split."""
    mods = "+".join(m["modalities"]) if vary else ""
    return (m["strategy"], mods, variant[m["run_dir"]], run_split(m).name)


def rank(key: str, known: Iterable[str]) -> int:
    """``key``'s place in ``known``; after all of them where it is not one."""
    known = list(known)
    return known.index(key) if key in known else len(known)


@functools.cache
def strategy_order() -> tuple[str, ...]:
    """The strategies in the report's order: the experiments' lists (conf/train.yaml:
    ``strategies``) in turn, each once; a strategy in none of them follows, by name."""
    lists = OmegaConf.load(CONF_DIR / "train.yaml").get("strategies") or {}
    order: list[str] = []
    for names in lists.values():
        order += [s for s in str(names).split(",") if s not in order]
    return tuple(order)


@dataclass(frozen=True)
class Group:
    """Runs of one strategy, senses ("" where no strategy's senses vary), variant and split,
    by ``run_dir``: a row of the report's tables."""

    strategy: str
    modalities: str
    variant: str
    split: str  # its name (``RunSplit.name``)
    runs: list[dict]

    @property
    def key(self) -> tuple[str, str, str, str]:
        return (self.strategy, self.modalities, self.variant, self.split)

    @property
    def run_split(self) -> RunSplit:
        """The split's fields (every run of the group has them)."""
        return run_split(self.runs[0])


@dataclass(frozen=True)
class Grouping:
    """``group_runs``' answer: the groups in the report's order (strategy as in
    ``strategy_order``, then by name, senses, variant and split)."""

    groups: list[Group]
    keys: list[str]  # the config keys that differ between runs of some strategy
    vary_modalities: bool  # whether the groups keep the senses apart (``senses_vary``)
    variant: dict[str, str]  # each run's variant (``variants``), by run_dir
    duplicates: list[tuple[str, str]]  # (run_dir, the run_dir of the same seed kept)

    def key_of(self, m: dict) -> tuple[str, str, str, str]:
        return group_key(m, self.variant, self.vary_modalities)

    def group_of(self, m: dict) -> Group:
        """The group of run ``m`` (one of the runs grouped)."""
        key = self.key_of(m)
        return next(g for g in self.groups if g.key == key)


def group_runs(
    runs: list[dict],
    select: Callable[[dict], bool] | None = None,
    once_per_seed: bool = True,
) -> Grouping:
    """The runs (``finished_runs``) by strategy x senses x variant x split, seeds pooled:
    the variants and whether senses vary are of all ``runs``; the groups hold the runs that
    ``select`` keeps (all by default), each seed once where ``once_per_seed`` (the same
    config and seed twice: the first by run_dir counted, the other in ``duplicates``)."""
    keys = variant_keys(runs)
    variant = variants(runs, keys)
    vary = senses_vary(runs)
    by_key: dict[tuple, list[dict]] = defaultdict(list)
    for m in sorted(runs, key=lambda m: m["run_dir"]):
        if select is None or select(m):
            by_key[group_key(m, variant, vary)].append(m)

    def order(key):
        return (rank(key[0], strategy_order()), *key)

    groups, duplicates = [], []
    for key in sorted(by_key, key=order):
        kept, first = [], {}
        for m in by_key[key]:
            draw = (m["seed"], run_fold(m))  # a seed once per fold
            if once_per_seed and draw in first:
                duplicates.append((m["run_dir"], first[draw]))
                continue
            first[draw] = m["run_dir"]
            kept.append(m)
        groups.append(Group(*key, runs=kept))
    return Grouping(
        groups=groups,
        keys=sorted({k for ks in keys.values() for k in ks}),
        vary_modalities=vary,
        variant=variant,
        duplicates=duplicates,
    )


def mean_std(values: list[float]) -> tuple[float, float]:
    """Accuracies (shares) as a group's figure in %: the mean and the sample standard
    deviation over runs (0 for one run), as the report and predict quote them."""
    a = np.array(values) * 100
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0

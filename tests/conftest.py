"""Shared fixtures: configs composed once through Hydra, one tiny simulated dataset per
session written by the real command line."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from fillsense.utils import compose as fillsense_config

REPO = Path(__file__).resolve().parents[1]


def _share_the_cores() -> None:
    """Under pytest-xdist (``make test``: ``-n 2``) each worker gets its share of the cores
    for torch, in its own process and (OMP_NUM_THREADS) in the commands it runs: two workers
    of 2 threads each on 2 cores make every op of a small net wait on a descheduled thread
    (docs/sweeps.md: 10x slower)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        import torch

        from fillsense.apps.train import job_threads

        share = job_threads("auto", {"n_jobs": workers})  # the train app's own rule
        os.environ["OMP_NUM_THREADS"] = str(share)
        torch.set_num_threads(share)


_share_the_cores()
# Bags written by the real rosbag2 recorder (tests/fixtures/rosbag2/NOTICE: where they come from).
FIXTURES = REPO / "tests" / "fixtures"


def compose_config(name: str, overrides: list[str] | None = None) -> dict:
    """The composed config ``name`` (e.g. ``simulate``) as a plain dict."""
    return OmegaConf.to_container(fillsense_config.compose_config(name, overrides), resolve=True)


@pytest.fixture(scope="session")
def sim_cfg() -> dict:
    """The simulator config at test size."""
    return compose_config("simulate", ["scale=tiny"])


def run_cli(
    module: str, *args: str, cwd: Path = REPO, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    env = os.environ | {"PYTHONUNBUFFERED": "1"} | (env or {})
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def run_main(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m module args`` run in this process, as ``-m`` runs it (runpy, the module as
    ``__main__``): its exit status and what it printed. For an app whose own process would
    spend most of its time importing Lightning (6 s here) before the part a test is about;
    run_cli starts the process where the process is the point."""
    import contextlib
    import io
    import runpy

    out, err, argv, code = io.StringIO(), io.StringIO(), sys.argv, 0
    sys.argv = [module, *args]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
    finally:
        sys.argv = argv
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.CompletedProcess(cmd, code, out.getvalue(), err.getvalue())


def shared_by_workers(tmp_path_factory, name: str, build):
    """``build(folder)`` (a JSON value) of a session fixture, made once for all pytest-xdist
    workers (under a lock, in the folder they share) rather than once by each: what one
    built, the others read."""
    import json

    from fillsense.utils.atomic import file_lock

    if "PYTEST_XDIST_WORKER" not in os.environ:
        return build(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent / f"shared-{name}"
    done = root.with_suffix(".json")
    with file_lock(root.with_suffix(".lock")):
        if not done.exists():
            root.mkdir(parents=True, exist_ok=True)
            done.write_text(json.dumps(build(root)))
    return json.loads(done.read_text())


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """``python -m fillsense.simulate scale=tiny`` as a user runs it (2 worker processes)."""

    def simulate(root: Path) -> str:
        out, logs = root / "sim" / "tiny", root / "simlogs"
        proc = run_cli(
            "fillsense.simulate",
            "scale=tiny",
            f"out_dir={out}",
            "workers=2",
            f"hydra.run.dir={logs}",
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "14 recordings" in proc.stdout, proc.stdout
        return str(out)

    return Path(shared_by_workers(tmp_path_factory, "tiny", simulate))


data_config = fillsense_config.data_config


@pytest.fixture(scope="session")
def tiny_cache_cfg(tiny_dataset: Path, tmp_path_factory) -> dict:
    """Data config of the tiny dataset, its cache built once per session."""
    from fillsense.ingest import ingest, ingest_settings, parse_data_config

    def build(root: Path) -> dict:
        cfg = data_config(tiny_dataset, root / "cache")
        ingest(ingest_settings(parse_data_config(cfg)), progress=False)
        return cfg

    return shared_by_workers(tmp_path_factory, "tiny-cache", build)


# The tiny dataset has 2 lifts per class: the recording split leaves one per class for
# training, nothing to select on, where the default recipe (unimodal=selected) falls back on
# the paper recipe's fixed epochs (test_the_default_recipe_falls_back_on_one_lift_per_class).
# The tiny runs use the paper's recipe directly, with fewer epochs. The default recipe's
# selection is tested on the known-answer data (tests/test_known_answer.py) and on the tiny
# data under split=sample.
# The reference learners beside every run (conf/reference/): a test of them, or of what shows
# them (the report, TensorBoard), asks for them with WITH_REFERENCES, at 20 boosting rounds,
# not 200 (still a real fit, at a fifth of the cost: test_strategies.py's 17 fits took 20 s of
# its 98 at 200 rounds, 3.5 s of 56 at 20, on 2 shared cores). The other tests' runs go
# without (reference=none), as their metrics need none: a fit of both learners is 0.2 s a
# tiny run in process and an import of scikit-learn (1.5 s) for each command line.
FEWER_ROUNDS = "++reference.settings={gradient_boosting:{max_iter:20}}"
WITH_REFERENCES = ["reference=default", FEWER_ROUNDS]
NO_REFERENCES = "reference=none"
TINY_TRAINING = [
    "unimodal=paper",
    "unimodal.vision.epochs=2",
    "unimodal.tactile.epochs=2",
    "unimodal.proprio.epochs=3",
    "strategy.epochs=2",
    NO_REFERENCES,
]


@functools.cache
def _strategy_shape(strategy: str, own: tuple[str, ...]) -> tuple[bool, bool]:
    """Whether the strategy (with the test's own ``strategy.*`` overrides) trains a net, and
    whether it has frame epochs: composed once per worker and strategy (a compose of the
    train config is a quarter of a second, and most tests ask for the same few)."""
    from fillsense.strategies.config import strategy_of

    cfg = fillsense_config.compose_config("train", [f"strategy={strategy}", *own]).strategy
    return strategy_of(cfg).trains, bool(cfg.get("frame_epochs"))


def train_config(tiny_cfg: dict, store: Path, strategy: str, extra: list[str] | None = None):
    """The train config composed through Hydra, pointed at the tiny cache and shrunk: the
    epochs of a strategy that trains (its kind says), two folds where it stacks."""
    extra = extra or []
    overrides = [
        f"strategy={strategy}",
        f"data.dataset_dir={tiny_cfg['dataset_dir']}",
        f"data.cache_dir={tiny_cfg['cache_dir']}",
        f"store_dir={store}",
        "logger=tensorboard",
        *[o for o in TINY_TRAINING if not o.startswith("strategy.")],
    ]
    if any(o.startswith("unimodal=") for o in extra):
        overrides.remove("unimodal=paper")  # the test picks its recipe
    # the test's own strategy settings, and a search path that finds its own strategy
    own = tuple(o for o in extra if "strategy" in o.split("=")[0] or o.startswith("hydra."))
    trains, frame_epochs = _strategy_shape(strategy, own)
    if trains:
        overrides += [o for o in TINY_TRAINING if o.startswith("strategy.")]
    if frame_epochs:  # a sequential kind's frame epochs before its lift epochs
        overrides.append("strategy.frame_epochs=1")
    overrides.append("++stacking.folds=2")  # cross-fit stacking's fold nets: two
    return fillsense_config.compose_config("train", overrides + extra)


def event_writers() -> set:
    """The TensorBoard event writers open in this process (each a thread and a file)."""
    import threading

    return {t for t in threading.enumerate() if type(t).__name__ == "_AsyncWriterThread"}


def _known_answer(tmp_path_factory, name: str, containers: bool) -> dict:
    import knownanswer
    from fillsense.ingest import ingest, ingest_settings, parse_data_config

    def build(root: Path) -> dict:
        dataset = knownanswer.write_dataset(root / "dataset", containers=containers)
        conf = knownanswer.write_config_dir(root / "conf", dataset, root / "cache")
        data = knownanswer.data_config(dataset, root / "cache")
        # its seed is Hydra's interpolation (resolved in a composed config); the cache has none
        cache = ingest(ingest_settings(parse_data_config({**data, "seed": 0})), progress=False)
        paths = {"root": root, "dataset": dataset, "conf": conf, "cache": cache}
        return {**{k: str(v) for k, v in paths.items()}, "data": data}

    ka = shared_by_workers(tmp_path_factory, name, build)
    return {**{k: Path(ka[k]) for k in ("root", "dataset", "conf", "cache")}, "data": ka["data"]}


@pytest.fixture(scope="session")
def known_answer(tmp_path_factory) -> dict:
    """The known-answer recordings (tests/knownanswer.py: Gaussian features of another
    robot's topics), their data config in a Hydra search path, the cache built once."""
    return _known_answer(tmp_path_factory, "knownanswer", containers=False)


@pytest.fixture(scope="session")
def known_answer_containers(tmp_path_factory) -> dict:
    """The same recordings, each a lift of one of three containers (a manifest column)."""
    return _known_answer(tmp_path_factory, "knownanswer_containers", containers=True)


def searched_data_config(
    conf: Path, data: str, store: Path, strategy: str, extra: list[str] | None = None
):
    """The train config on a data config ``conf/data/<data>.yaml`` of a test's own,
    found through Hydra's search path."""
    return fillsense_config.compose_config(
        "train",
        [
            f"hydra.searchpath=[file://{conf}]",
            f"data={data}",
            f"strategy={strategy}",
            f"store_dir={store}",
            NO_REFERENCES,
            *(extra or []),
        ],
    )


def known_answer_config(ka: dict, strategy: str, extra: list[str] | None = None):
    """The train config on the known-answer data."""
    return searched_data_config(ka["conf"], "knownanswer", ka["root"] / "store", strategy, extra)


# The files that take longest (make test prints the 10 slowest tests), first: pytest-xdist
# hands whole files to its workers in collection order (--dist loadfile with
# --no-loadscope-reorder; by default it reorders them by their number of tests, which put
# the few long sweep and known-answer tests last), so the long ones start early and the
# short ones fill in around them instead of leaving one worker a tail.
# By each file's summed durations in a full run (2026-12-21), except that the known-answer
# file comes second: it builds its own data, while the first worker simulates the tiny
# dataset that most of the others wait for.
LONGEST_FIRST = (
    "test_sweep.py",
    "test_known_answer.py",
    "test_known_answer_fusion.py",
    "test_export.py",
    "test_results.py",
    "test_strategies.py",
    "test_robustness.py",
    "test_simulate.py",
    "test_selection.py",
    "test_reliability.py",
    "test_temporal.py",
    "test_configs.py",
    "test_senses.py",
)


def pytest_collection_modifyitems(items) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))


def stream_verdicts(classifier, bag: Path, recording: str) -> list:
    """A bag's messages, in its order, through a live classifier (``LiftClassifier``): its
    verdicts, the lift's last ones flushed."""
    from fillsense.bags.reader import Bag

    classifier.reset(recording)
    out = []
    messages = Bag(bag).messages(
        classifier.topics,
        time_base=classifier.settings.time_base,
        lazy=list(classifier.engine.cameras),
    )
    for topic, t, _, msg in messages:
        out += classifier.feed(topic, t, msg)
    return out + classifier.finish()


def net_curves(logs: Path, names: set[str] | None = None) -> dict[str, dict[str, list[float]]]:
    """The learning curves under a log root (the store's ``logs/``), by net (of ``names``,
    default all): each scalar tag's values."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for d in sorted(Path(logs).iterdir()):
        if names is not None and d.name not in names:
            continue
        acc = EventAccumulator(str(d))
        acc.Reload()
        out[d.name] = {t: [e.value for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    return out

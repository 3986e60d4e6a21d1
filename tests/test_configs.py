"""Every config composes: each option of each config group under the app that uses it, and
each experiment with every strategy it sweeps (a renamed key, a stale interpolation or a
strategy the list names but conf/strategy/ lacks fails here, not hours into a sweep)."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fillsense.strategies.config import strategy_of
from fillsense.utils.compose import compose_config
from fillsense.utils.paths import CONF_DIR

APPS = ("train", "ingest", "simulate")  # the primary configs, conf/<app>.yaml


def _groups(app: str) -> list[str]:
    """The config groups of an app's defaults list (``- data: simulated``)."""
    defaults = OmegaConf.to_container(OmegaConf.load(CONF_DIR / f"{app}.yaml")).get("defaults")
    return [k for d in defaults or [] if isinstance(d, dict) for k in d if "/" not in k]


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


GROUP_OPTIONS = [
    (app, group, option) for app in APPS for group in _groups(app) for option in _options(group)
]
EXPERIMENTS = _options("experiment")


def _nested_groups() -> set[str]:
    """The config groups that options of the apps' groups compose by an absolute path in
    their own defaults lists (``- /optimizer@image.optimizer: adam``)."""
    found = set()
    for path in CONF_DIR.glob("*/*.yaml"):
        defaults = OmegaConf.to_container(OmegaConf.load(path)).get("defaults") or []
        for d in defaults:
            for k in d if isinstance(d, dict) else []:
                if k.startswith("/"):
                    found.add(k[1:].split("@")[0].split("/")[0])
    return found


def test_every_config_group_belongs_to_an_app():
    used = {group for app in APPS for group in _groups(app)}
    folders = {p.name for p in CONF_DIR.iterdir() if p.is_dir()}
    composed = used | _nested_groups()
    assert folders == composed, f"config folders no app composes: {sorted(folders - composed)}"
    assert "optimizer" in composed - used  # the recipes' optimizers (conf/unimodal/)
    assert len(GROUP_OPTIONS) >= 20 and "experiment" in used


@pytest.mark.parametrize(("app", "group", "option"), GROUP_OPTIONS)
def test_every_group_option_composes(app, group, option):
    cfg = _composed(app, f"{group}={option}")
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved
    if app == "train":  # the strategy (this group's option or the default) names its kind
        kind = strategy_of(cfg.strategy)
        assert kind.name == cfg.strategy.name
    if group == "strategy":
        assert cfg.strategy.name == option  # conf/strategy/<name>.yaml names itself


@functools.cache
def _composed(app: str, *overrides: str):
    """``compose_config(app, overrides)``, once per worker: several tests read the same
    config (they only read it), and a compose of the train config is a quarter of a second."""
    return compose_config(app, list(overrides))


@functools.cache
def _sweep(experiment: str) -> dict[str, str]:
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", [f"experiment={experiment}"], return_hydra_config=True)
    return OmegaConf.to_container(cfg.hydra.sweeper.params, resolve=True)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes_with_every_strategy_it_sweeps(experiment):
    params = _sweep(experiment)
    strategies = params["strategy"].split(",")
    assert set(strategies) <= set(_options("strategy")), params["strategy"]
    for strategy in strategies:
        cfg = compose_config("train", [f"experiment={experiment}", f"strategy={strategy}"])
        OmegaConf.to_container(cfg, resolve=True)
        assert strategy_of(cfg.strategy).name == strategy


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_a_sweep_trains_each_unimodal_net_before_a_fusion_asks_for_it(experiment):
    """The sweeps loop over strategies outermost, unimodal ones first: with the launcher's
    jobs in that order, a sense's net is trained by its own job, and only the first fusion
    jobs can find one still training and wait on its lock with a core idle, not those of
    every protocol's block (make demo's sweep: 8.6 s less in about 150, 2026-12-22). The
    order changes no result."""
    params = _sweep(experiment)
    assert next(iter(params)) == "strategy", params
    strategies = params["strategy"].split(",")
    fuses = [strategy_of(_composed("train", f"strategy={s}").strategy).fuses for s in strategies]
    assert fuses == sorted(fuses), strategies  # no unimodal strategy after a fusion


def test_the_strategy_list_lives_once():
    """The experiments sweep the list of conf/train.yaml; the report's order follows it."""
    from fillsense.rundir.scan import strategy_order

    lists = compose_config("train").strategies
    own_sweeps = 0
    for experiment in EXPERIMENTS:
        assert _sweep(experiment)["strategy"] in lists.values(), experiment
        own = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "experiment" / f"{experiment}.yaml"))
        raw = own.get("hydra", {}).get("sweeper", {}).get("params", {}).get("strategy")
        # its own sweep (leakfree inherits paper's): an interpolation of the list, not a copy
        assert raw is None or raw.startswith("${strategies."), (experiment, raw)
        own_sweeps += raw is not None
    assert own_sweeps, "no experiment sweeps a strategy list of its own"
    paper = tuple(lists.paper.split(","))
    assert strategy_order()[: len(paper)] == paper
    assert set(strategy_order()) == {s for names in lists.values() for s in names.split(",")}


def test_a_strategy_config_is_strict_and_the_old_stacking_keys_are_aliases(caplog):
    """A key its class does not take is an error naming it (a misspelt yaml key is not
    ignored); mid fusion's old stacking keys still work, read as the stacking group's."""
    import pytest

    from fillsense.strategies.config import with_aliases
    from fillsense.strategies.errors import StrategyError
    from fillsense.strategies.stacking import Stacking

    cfg = compose_config("train", ["strategy=soft_vote", "+strategy.rules=hard"])
    with pytest.raises(StrategyError, match=r"strategy.rules is not a setting of Vote.*rule"):
        strategy_of(cfg.strategy)
    cfg = compose_config("train", ["strategy=mid_fusion", "++strategy.fold=3"])
    with pytest.raises(StrategyError, match="strategy.fold is not a setting of MidFusion"):
        strategy_of(cfg.strategy)
    old = compose_config(
        "train", ["strategy=mid_fusion", "strategy.stacking=in_sample", "strategy.folds=3"]
    )
    with caplog.at_level("WARNING", logger="fillsense.strategies.config"):
        new = with_aliases(old)
    assert Stacking.of(new) == Stacking("in_sample", 3, "full")
    assert "strategy.stacking is the old name of stacking.method" in caplog.text
    assert strategy_of(new.strategy).name == "mid_fusion"
    with pytest.raises(StrategyError, match="moved to the stacking group"):
        strategy_of(compose_config("train", ["strategy=tactile", "+strategy.stacking=x"]).strategy)


def test_every_app_has_a_console_script_and_a_module_entry_point():
    """Each module of fillsense/apps/ runs as ``fillsense-<app>`` (pyproject's scripts) and as
    ``python -m fillsense.<app>`` (an entry-point module that calls the app's main)."""
    import importlib.util

    try:
        import tomllib  # novermin: 3.11 on, tomli before (a dev dependency there)
    except ModuleNotFoundError:
        import tomli as tomllib

    import fillsense.apps

    apps_dir = Path(fillsense.apps.__file__).parent
    apps = sorted(p.stem for p in apps_dir.glob("*.py") if p.stem != "__init__")
    assert len(apps) == 10, apps
    pyproject = tomllib.loads((apps_dir.parents[2] / "pyproject.toml").read_text())
    scripts = pyproject["project"]["scripts"]
    assert scripts == {
        f"fillsense-{app.replace('_', '-')}": f"fillsense.apps.{app}:main" for app in apps
    }
    for app in apps:
        module = (
            f"fillsense.{app}" if app not in ("simulate", "ingest") else f"fillsense.{app}.__main__"
        )
        spec = importlib.util.find_spec(module)
        assert spec is not None, module
        assert f"from fillsense.apps.{app} import main" in Path(spec.origin).read_text()


def test_the_books_small_ablation_sweeps_what_it_says():
    """docs/sweeps.md's small ablation: its command-line values replace the experiment's
    own, so it is 2 fusions x 2 subsets x 2 seeds, and every job composes."""
    import re
    import shlex

    from hydra.core.override_parser.overrides_parser import OverridesParser

    from fillsense.rundir.sweep_outcome import planned_jobs

    book = (CONF_DIR.parent / "docs" / "sweeps.md").read_text()
    block = re.search(r"### A small ablation.*?```bash\n(.*?)```", book, re.S)[1]
    command = block.replace("\\\n", " ").splitlines()[0]
    args = shlex.split(command)
    overrides = args[args.index("fillsense.train") + 2 :]  # after the multirun flag, -m
    parsed = OverridesParser.create().parse_overrides(overrides)
    fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
    base = _train_with_hydra(fixed)
    params = OmegaConf.to_container(base.hydra.sweeper.params, resolve=True)
    jobs = planned_jobs(params, overrides)
    assert len(jobs) == 8
    seen = set()
    for job in jobs:
        cfg = _train_with_hydra(list(job))
        seen.add((cfg.strategy.name, tuple(cfg.modalities), cfg.seed))
        assert cfg.data.preprocess.image_size == 64 and cfg.unimodal.name == "paper_demo"
    assert {m for _, m, _ in seen} == {("vision", "tactile"), ("tactile", "proprio")}
    assert {s for s, _, _ in seen} == {"soft_vote", "mid_fusion"} and len(seen) == 8


def _train_with_hydra(overrides: list[str]):
    """The train config with its ``hydra`` node (the sweeper's params), as a job sees it."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize(
    ("headline", "base"), [("headline", "demo"), ("headline_unseen", "unseen")]
)
def test_the_headline_is_its_base_experiment_on_the_test_seeds_alone(headline, base):
    """make headline publishes make demo's and make unseen's experiments, changed in nothing
    but the run seeds (100-109, frozen, none of them tuned on) and the sweep's name; the
    Makefile simulates its test world with a simulator seed other than the demo's."""
    from fillsense.rundir.sweep_outcome import planned_jobs

    def jobs(experiment: str) -> tuple[set, set, dict]:
        cfg = _train_with_hydra([f"experiment={experiment}"])
        params = OmegaConf.to_container(cfg.hydra.sweeper.params, resolve=True)
        planned = planned_jobs(params, [])
        seeds = {o.split("=", 1)[1] for job in planned for o in job if o.startswith("seed=")}
        rest = {tuple(o for o in job if not o.startswith("seed=")) for job in planned}
        content = OmegaConf.to_container(cfg, resolve=False)
        content.pop("hydra"), content.pop("experiment_name")
        return seeds, rest, content

    seeds, rest, content = jobs(headline)
    base_seeds, base_rest, base_content = jobs(base)
    assert seeds == {str(s) for s in range(100, 110)} and not seeds & base_seeds
    assert rest == base_rest and content == base_content
    makefile = (CONF_DIR.parent / "Makefile").read_text()
    world = int(makefile.split("TEST_WORLD_SEED := ")[1].split()[0])
    simulate = compose_config("simulate")
    assert world != simulate.seed  # make demo simulates with the config's own seed
    assert f"experiment={headline} data.dataset_dir=$(TEST_WORLD)" in makefile

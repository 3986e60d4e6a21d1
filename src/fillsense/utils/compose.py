"""Composing the project's Hydra configs outside a Hydra app (tests, benchmarks, tools)."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.errors import HydraException, MissingConfigException
from omegaconf import DictConfig, OmegaConf

from fillsense.formats.inert_keys import dirname_excludes
from fillsense.formats.run_files import job_dirname
from fillsense.ingest.data_config import DataConfigError
from fillsense.utils.paths import CONF_DIR


def sense_subsets(senses: Sequence[str]) -> str:
    """Every subset of at least two ``senses`` as a Hydra sweep list, smallest first, each in
    the senses' order: ``[vision,tactile],[vision,proprio],[tactile,proprio],[vision,...]``
    (``${fillsense.subsets:${data.modalities}}``, experiment=ablation)."""
    senses = list(senses)
    return ",".join(
        "[" + ",".join(c) + "]" for n in range(2, len(senses) + 1) for c in combinations(senses, n)
    )


OmegaConf.register_new_resolver("fillsense.subsets", sense_subsets, replace=True)
# the overrides a sweep job's directory name leaves out (conf/train.yaml: hydra.job.config.
# override_dirname.exclude_keys), from the one list of what changes no result
OmegaConf.register_new_resolver("fillsense.dirname_excludes", dirname_excludes, replace=True)
# a sweep job's directory name, kept under the file system's limit (formats/run_files.py)
OmegaConf.register_new_resolver("fillsense.job_dirname", job_dirname, replace=True)


def compose_config(name: str, overrides: list[str] | None = None) -> DictConfig:
    """``conf/<name>.yaml`` composed with ``overrides``, as Hydra's apps see it."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=overrides or [])


def data_config(
    dataset: str | Path, cache: str | Path, overrides: list[str] | None = None
) -> dict[str, Any]:
    """The default data config pointed at ``dataset`` with its cache in ``cache``."""
    cfg = compose_config(
        "ingest", [f"data.dataset_dir={dataset}", f"data.cache_dir={cache}", *(overrides or [])]
    )
    return OmegaConf.to_container(cfg.data, resolve=True)


def load_data_config(name: str) -> dict[str, Any]:
    """The data config ``conf/data/<name>.yaml``, or a path to one (a robot's config kept
    outside the checkout: ``--data ~/robot/conf/data/arm.yaml``), composed by Hydra, as a
    plain dict (``parse_data_config`` checks it)."""
    path = Path(name).expanduser()
    if path.suffix in (".yaml", ".yml") or len(path.parts) > 1:
        if not path.is_file():
            raise DataConfigError(f"--data {name}: no such data config file")
        try:
            with initialize_config_dir(str(path.resolve().parent), version_base="1.3"):
                # under its package, as Hydra composes data=<name>: ${oc.select:seed,0} looks
                # for the root's seed, not its own
                cfg = OmegaConf.create({"data": compose(path.stem)})
        except (HydraException, OSError, ValueError) as e:
            raise DataConfigError(f"--data {name}: cannot load it as a data config ({e})") from None
    else:
        try:
            cfg = compose_config("data/" + name)
        except MissingConfigException:
            known = sorted(p.stem for p in (Path(CONF_DIR) / "data").glob("*.yaml"))
            raise DataConfigError(
                f"no data config {name!r} in {Path(CONF_DIR) / 'data'}; known: {known}"
            ) from None
    # A group file composes under its package: {"data": {...}}.
    if list(cfg.keys()) == ["data"]:
        cfg = cfg["data"]
    return OmegaConf.to_container(cfg, resolve=True)

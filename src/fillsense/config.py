"""Composing the project's Hydra configs outside a Hydra app (tests, benchmarks, tools)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from fillsense.paths import CONF_DIR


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

"""``python -m fillsense.simulate``: write a simulated dataset folder (Hydra app)."""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from fillsense.utils.paths import CONF_DIR


@hydra.main(config_path=str(CONF_DIR), config_name="simulate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from fillsense.simulate.dataset import (
        SimConfigError,
        SimulationError,
        format_summary,
        simulate_dataset,
    )

    try:
        info = simulate_dataset(OmegaConf.to_container(cfg, resolve=True))
    except (SimConfigError, SimulationError) as e:
        print(f"fillsense.simulate: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(format_summary(info))

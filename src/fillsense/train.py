"""``python -m fillsense.train strategy=<name> [seed=..] [modalities=[..]]``: train and
evaluate one strategy for one seed; writes metrics.json, predictions.csv, split.json,
checkpoints and TensorBoard events into the run directory."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig

from fillsense.paths import CONF_DIR

log = logging.getLogger("fillsense.train")


def run(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    from fillsense.strategies.build import build_strategy, check_strategy, save_final
    from fillsense.strategies.metrics import FillMetrics
    from fillsense.strategies.store import ModelStore

    run_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    s = cfg.strategy
    modalities = sorted(cfg.modalities or s.modalities)
    check_strategy(s, modalities, list(cfg.data.modalities))
    dm = instantiate(cfg.data, load=modalities, _convert_="all")
    dm.prepare_data()
    dm.setup("fit")
    dm.save_split(run_dir / "split.json")
    store = ModelStore(cfg.store_dir)
    module, fit = build_strategy(cfg, dm, store, modalities)

    metrics_cb = FillMetrics(dm.class_names)
    logger = instantiate(cfg.logger, save_dir=str(run_dir)) if cfg.get("logger") else False
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values()]
    trainer = instantiate(
        cfg.trainer,
        max_epochs=fit["max_epochs"] if fit else 1,
        logger=logger,
        callbacks=[metrics_cb, *callbacks],
        default_root_dir=str(run_dir),
    )
    if fit:
        trainer.fit(module, train_dataloaders=fit["train"], val_dataloaders=dm.val_dataloader())
    trainer.validate(module, dataloaders=dm.val_dataloader(), verbose=False)
    header = {
        "strategy": s.name,
        "modalities": modalities,
        "seed": int(cfg.seed),
        "split": dm.split_method,
    }
    if trainer.global_rank != 0:
        return {}
    metrics = metrics_cb.write(
        run_dir, header, dm.index, has_undecided=s.kind == "vote" and s.get("rule") == "hard"
    )
    save_final(module, run_dir)
    if logger:
        logger.log_hyperparams(
            {
                "strategy": s.name,
                "modalities": ",".join(modalities),
                "seed": int(cfg.seed),
                "split": dm.split_method,
            },
            {
                "hp/accuracy": metrics["accuracy"],
                **{f"hp/acc_{c}": v for c, v in metrics["per_class_accuracy"].items()},
            },
        )
    log.info(
        "%s %s seed %d: accuracy %.3f on %d validation samples (store: %d trained, %d reused)",
        s.name,
        modalities,
        cfg.seed,
        metrics["accuracy"],
        metrics["n_val"],
        len(store.trained),
        len(store.reused),
    )
    return metrics


@hydra.main(config_path=str(CONF_DIR), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    from fillsense.ingest import DataConfigError, IngestError
    from fillsense.strategies.build import StrategyError

    try:
        metrics = run(cfg, Path(HydraConfig.get().runtime.output_dir))
    except (StrategyError, DataConfigError, IngestError) as e:
        print(f"fillsense.train: error: {e}", file=sys.stderr)
        sys.exit(2)
    if metrics:
        print(
            f"{cfg.strategy.name} seed={cfg.seed}: accuracy {metrics['accuracy']:.4f} "
            f"(n_val {metrics['n_val']})"
        )
        return metrics["accuracy"]
    return None


if __name__ == "__main__":
    main()

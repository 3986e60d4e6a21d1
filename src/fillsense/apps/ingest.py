"""``python -m fillsense.ingest [data=...] [data.key=value ...]``: build the sample cache."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from fillsense.formats import cache_files
from fillsense.utils.paths import CONF_DIR


def summary(cache: Path) -> str:
    meta = cache_files.read_meta(cache)
    labels = Counter(row[cache_files.COL_LABEL] for row in cache_files.read_index(cache))
    dropped: Counter = Counter()
    for stats in meta["recordings"].values():
        dropped.update(stats["dropped"])
    lead = sum(s["lead"] for s in meta["recordings"].values())
    lines = [
        f"cache {cache}",
        f"  {meta['samples']} samples from {len(meta['recordings'])} recordings "
        f"({lead} lead samples considered)",
        "  " + ", ".join(f"{m} {tuple(d)}" for m, d in meta["dims"].items()),
    ]
    lines += [f"  {c:<14}{labels.get(c, 0):>7}" for c in meta["class_names"]]
    lines += [f"  dropped: {k}: {v}" for k, v in sorted(dropped.items())]
    for rec, stats in meta["recordings"].items():
        for file, t in stats.get("truncated", {}).items():
            lines.append(
                f"  truncated: {rec}: {file}: valid prefix read, the last "
                f"{t['lost_bytes']} bytes lost"
            )
    lines += [f"  left out (bad): {r}: {e}" for r, e in meta.get("skipped", {}).items()]
    return "\n".join(lines)


@hydra.main(config_path=str(CONF_DIR), config_name="ingest", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from fillsense.ingest import (
        DataConfigError,
        IngestError,
        ingest,
        ingest_settings,
        parse_data_config,
    )
    from fillsense.utils.console import quiet_console

    # the progress bar and the summary; each recording's line is in ingest.log
    # (hydra.verbose=true: on the console too)
    quiet_console(bool(HydraConfig.get().verbose), lightning=False)
    try:
        data = parse_data_config(OmegaConf.to_container(cfg.data, resolve=True))
        cache = ingest(ingest_settings(data))
    except (DataConfigError, IngestError) as e:
        print(f"fillsense.ingest: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(summary(cache))

"""The LightningDataModule, splits and normalisation. Reads the ingestion cache only.

The DataModule's names are imported from here on first use, not with the package: the
normalisation (``data.normalise``) and the splits are read without Lightning (the deployed
path, ``fillsense.deploy``, normalises as training does)."""

from __future__ import annotations

from typing import Any

__all__ = ["CachedSamples", "FillDataModule", "build_datamodule", "identity_collate"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from fillsense.data import datamodule

        return getattr(datamodule, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

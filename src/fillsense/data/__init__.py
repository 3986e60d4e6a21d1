"""The LightningDataModule, splits and normalisation. Reads the ingestion cache only."""

from fillsense.data.datamodule import (
    CachedSamples,
    FillDataModule,
    build_datamodule,
    identity_collate,
)

__all__ = ["CachedSamples", "FillDataModule", "build_datamodule", "identity_collate"]

"""The LightningDataModule, splits and normalisation. Reads the ingestion cache only."""

from fillsense.data.datamodule import CachedSamples, FillDataModule

__all__ = ["CachedSamples", "FillDataModule"]

"""Ingestion: ROS 2 bags -> held phase -> synchronised samples -> preprocessed cache.

Knows nothing of Lightning or the nets."""

from fillsense.ingest.cache import cache_key, ingest
from fillsense.ingest.config import IngestSettings, ingest_settings
from fillsense.ingest.data_config import (
    DataConfig,
    DataConfigError,
    ImageStream,
    VectorStream,
    parse_data_config,
)
from fillsense.ingest.recording import IngestError

__all__ = [
    "DataConfig",
    "DataConfigError",
    "ImageStream",
    "IngestError",
    "IngestSettings",
    "VectorStream",
    "cache_key",
    "ingest",
    "ingest_settings",
    "parse_data_config",
]

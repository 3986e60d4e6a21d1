"""Ingestion: ROS 2 bags -> held phase -> synchronised samples -> preprocessed cache.

Knows nothing of Lightning or the nets."""

from fillsense.ingest.cache import ingest
from fillsense.ingest.config import DataConfigError, IngestSettings, ingest_settings
from fillsense.ingest.recording import IngestError

__all__ = ["DataConfigError", "IngestError", "IngestSettings", "ingest", "ingest_settings"]

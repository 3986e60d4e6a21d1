"""A trained strategy off the training stack: its inference path exported as one ONNX or
TorchScript file with a JSON sidecar (``export``), and run back (``ExportedModel``)."""

from fillsense.deploy.export import FORMATS, SIDECAR, ExportedModel, ExportError, export_run

__all__ = ["FORMATS", "SIDECAR", "ExportError", "ExportedModel", "export_run"]

"""fillsense: multimodal container-content classification on robots."""

__version__ = "0.1.0"

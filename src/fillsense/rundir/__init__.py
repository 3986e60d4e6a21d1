"""The run directory's format: what a trained run writes and how apps find runs in a sweep."""

"""A batch's keys beside its senses (a batch is a dict keyed by sense, plus ``"label"`` and
``"index"``): the lift ids of a batch of whole lifts, and each sense's presence mask. The
DataModule and the stacking features write them; the inference paths, the LightningModules
and the exported modules read them."""

from __future__ import annotations

# Each row's lift id (N,), in the batches of a temporal kind's loader
# (``FillDataModule.loader(..., lifts=True)``): whole lifts, each a run of rows in time order.
LIFT_KEY = "lift"


def present_key(sense: str) -> str:
    """The key of a sense's per-sample presence, a bool (N,) mask: where it is False the
    sample's sense is missing, as if the batch lacked it."""
    return f"present/{sense}"

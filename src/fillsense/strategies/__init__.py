"""Strategies as LightningModules, the shared metrics callback and the unimodal model store.

Decision fusion (``voting``) is kept apart from feature fusion (the nets in ``modules``)."""

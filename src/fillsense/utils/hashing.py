"""Content keys: the SHA-256 of a JSON-able value, the same for equal content whatever the
order of its dicts' keys (non-JSON leaves, e.g. paths, by their ``str``)."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def json_digest(obj: Any) -> str:
    """The full hex digest; callers that name things keep a prefix of it."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()

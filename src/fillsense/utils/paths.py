"""Where the project's configuration lives, overridable for installed copies."""

from __future__ import annotations

import os
from pathlib import Path

# The repository's conf/ next to src/; FILLSENSE_CONF points elsewhere (an installed wheel,
# a lab's own config tree).
CONF_DIR = Path(os.environ.get("FILLSENSE_CONF", Path(__file__).resolve().parents[3] / "conf"))

"""The code runs on every Python that pyproject promises, from 3.10 (ROS 2 Humble's) on.
Python 3.10 is not installed where the tests run, so vermin, which reads the code and knows
in which version each module, function and syntax appeared, is the check: an API newer than
3.10 (``hashlib.file_digest``, ``tomllib``, ``typing.Self``, ``except*``, ...) fails it."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

from conftest import REPO

FLOOR = "3.10"  # pyproject's requires-python
CHECKED = ("src", "examples", "benchmarks", "tests")  # what a user installs, runs or tests


def vermin_violations(*paths: str) -> subprocess.CompletedProcess:
    # vermin has no __main__ module: its console script calls vermin.main
    return subprocess.run(
        [sys.executable, "-c", "import sys, vermin; sys.exit(vermin.main())"]
        + [f"--target={FLOOR}-", "--no-tips", "--violations", *paths],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_no_api_newer_than_the_floor():
    assert importlib.util.find_spec("vermin"), "vermin is a dev dependency: pip install -e '.[dev]'"
    proc = vermin_violations(*CHECKED)
    assert proc.returncode == 0, f"APIs newer than Python {FLOOR}:\n{proc.stdout}{proc.stderr}"


def test_the_check_catches_an_api_newer_than_the_floor(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text('import hashlib\n\nhashlib.file_digest(open(__file__, "rb"), "sha256")\n')
    proc = vermin_violations(str(planted))
    assert proc.returncode != 0
    assert "hashlib.file_digest" in proc.stdout

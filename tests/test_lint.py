"""Lint and format (ruff, configured in pyproject.toml) are part of the test run, so style drift fails CI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TREES = ["companion", "sim_bridge", "tests"]


def test_ruff_lint_clean() -> None:
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", *TREES], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_format_clean() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", *TREES], cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr

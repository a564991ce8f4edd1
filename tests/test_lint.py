"""``ruff check`` is clean over the code the project ships and its tests (config in pyproject.toml)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PATHS = ("hccbench", "robots", "solvers", "tasks", "tests")


def ruff_command() -> list[str] | None:
    if importlib.util.find_spec("ruff") is not None:
        return [sys.executable, "-m", "ruff"]
    exe = shutil.which("ruff")
    return [exe] if exe else None


def test_ruff_check_is_clean() -> None:
    cmd = ruff_command()
    if cmd is None:
        pytest.skip("ruff is not installed (pip install ruff, or the [test] extra)")
    res = subprocess.run([*cmd, "check", "--no-cache", *PATHS], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"ruff check {' '.join(PATHS)} failed:\n{res.stdout}{res.stderr}"

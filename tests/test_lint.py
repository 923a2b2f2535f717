"""Lint and type check, as CI runs them: ``ruff check`` on the repository and ``mypy`` on the
files pyproject.toml names (the estimator and the MAVLink link), both configured there and in
the test extra."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *argv], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_finds_nothing():
    out = _run("ruff", "check", "--no-cache", "--output-format", "concise", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_on_the_typed_packages_finds_nothing(tmp_path):
    out = _run("mypy", "--cache-dir", str(tmp_path / "mypy-cache"))
    assert out.returncode == 0 and "Success: no issues found" in out.stdout, out.stdout + out.stderr

"""Repository promises: the README's commands, CI, the CLI entry point."""
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", quick, flags=re.S)


def test_quick_start_has_exactly_two_commands():
    cmds = _readme_commands()
    assert len(cmds) == 2, cmds
    assert "tagnav demo" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command_exactly():
    test_cmd = _readme_commands()[1].strip()
    ci_lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_cmd in ci_lines
    assert "set -euo pipefail" in ci_lines


def test_cli_help_and_version():
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("tagnav "), out
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "demo" in out.stdout, out.stdout + out.stderr


def test_estimator_imports_nothing_of_ours_but_itself():
    for path in (ROOT / "estimator").rglob("*.py"):
        src = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+(gcs|link|tools)\b", src, flags=re.M), path
    for path in (ROOT / "link").rglob("*.py"):
        src = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+(gcs|tools)\b", src, flags=re.M), path

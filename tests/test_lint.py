"""Lint and type check, as CI runs them: ``ruff check`` on the repository, ruff's complexity
limit (C901, ``max-complexity`` in pyproject.toml) for every function but the ones listed below,
and ``mypy`` on the files pyproject.toml names, all configured there and in the test extra."""
from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *argv], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_finds_nothing():
    out = _run("ruff", "check", "--no-cache", "--output-format", "concise", ".")
    assert out.returncode == 0, out.stdout + out.stderr


#: Functions over the complexity limit when it was set ("path::name"). The list may only shrink: a
#: new function over the limit fails, and so does an entry that is no longer over it (remove it).
OVER_THE_COMPLEXITY_LIMIT = {
    "estimator/camera_model.py::__post_init__",
    "estimator/filter/config.py::__post_init__",
    "estimator/init.py::init_from_pnp",
    "estimator/smoother.py::audit_flight",
    "estimator/smoother.py::smooth_flight",
    "estimator/survey.py::survey",
    "estimator/tagmap_formats.py::_ros2_tagmap",
    "gcs/calibrate.py::board_page_figure",
    "gcs/config.py::_camera_entries",
    "gcs/config_bus.py::check_bus",
    "gcs/config.py::_coerce",
    "gcs/config.py::validate",
    "gcs/demo.py::fly",
    "gcs/mcap_read.py::iter_messages",
    "gcs/mcap_read.py::records",
    "gcs/record.py::read_records",
    "gcs/recording.py::check_record",
    "gcs/sitl_report.py::analyse",
    "gcs/study/mc_propagation.py::run_propagation_cell",
    "gcs/survey.py::run",
    "link/bus.py::to_zenoh_json",
    "link/fakevehicle/render.py::render_at",
    "link/fakevehicle/rtsp.py::_answer",
    "link/fakevehicle/scenario.py::parse_scenario",
    "link/sitl.py::_handle",
    "link/video/rtp.py::feed",
    "link/video/container.py::_demux_av",
    "link/video/udp_receiver.py::_run_udp",
    "link/video/ts.py::feed",
    "tests/test_video.py::test_a_ts_frame_of_unknown_length_is_not_cut_by_a_pause_of_its_sender",
    "tools/bench_fleet.py::main",
}


def test_no_new_function_over_the_complexity_limit():
    out = _run("ruff", "check", "--no-cache", "--select", "C901", "--output-format", "concise", ".")
    found = {f"{path}::{name}" for path, name in re.findall(r"^([^:\n]+):\d+:\d+: C901 `([^`]+)`", out.stdout, re.M)}
    assert out.returncode in (0, 1) and (found or out.returncode == 0), out.stdout + out.stderr
    new, gone = sorted(found - OVER_THE_COMPLEXITY_LIMIT), sorted(OVER_THE_COMPLEXITY_LIMIT - found)
    assert not new, "over the complexity limit (split the function):\n" + "\n".join(
        line for line in out.stdout.splitlines() if any(f"`{n.split('::')[1]}`" in line and line.startswith(n.split("::")[0])
                                                      for n in new))
    assert not gone, "no longer over the complexity limit: remove from OVER_THE_COMPLEXITY_LIMIT:\n" + "\n".join(gone)


def not_strict_optional(pyproject: dict) -> set[str]:
    """The modules of the mypy overrides in ``pyproject`` (parsed) that turn strict optional off."""
    out: set[str] = set()
    for o in pyproject.get("tool", {}).get("mypy", {}).get("overrides", []):
        if o.get("strict_optional") is False:
            mods = o.get("module", [])
            out |= {mods} if isinstance(mods, str) else set(mods)
    return out


def test_not_strict_optional_reads_every_override():
    doc = tomllib.loads('[tool.mypy]\nstrict_optional = true\n'
                        '[[tool.mypy.overrides]]\nmodule = ["a.b", "c"]\nstrict_optional = false\n'
                        '[[tool.mypy.overrides]]\nmodule = "d"\nstrict_optional = false\n'
                        '[[tool.mypy.overrides]]\nmodule = ["e"]\nignore_missing_imports = true\n')
    assert not_strict_optional(doc) == {"a.b", "c", "d"}


def test_no_module_turns_strict_optional_off():
    listed = sorted(not_strict_optional(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))))
    assert not listed, ("pyproject.toml turns strict optional off for modules that had it: "
                        f"{listed}; narrow their Optional values instead")


def test_mypy_on_the_typed_packages_finds_nothing(tmp_path):
    out = _run("mypy", "--cache-dir", str(tmp_path / "mypy-cache"))
    assert out.returncode == 0 and "Success: no issues found" in out.stdout, out.stdout + out.stderr

"""The package as ``pip install .`` gives it: the wheel built from a copy of the sources, installed
(not editable) into a fresh virtual environment without any download, and the ``tagnav`` it
installs run from a folder outside the checkout: the shipped config, ``init``, and a short demo.

The fresh environment reaches this interpreter's installed dependencies through a ``.pth``
file; nothing of the checkout is on its path, so what runs is the installed package.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "gcs", "link", "estimator", "configs")


def _run(argv, cwd, timeout=120.0, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv python, venv bin folder, wheel path, run folder, env) of the installed wheel."""
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:   # a copy: the build neither sees nor leaves build/ or egg-info in the checkout
        s = ROOT / name
        if s.is_dir():
            shutil.copytree(s, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(s, src / name)
    out = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                "--verbose", "-w", tmp / "dist", src], cwd=tmp, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    # setuptools' own warnings (a deprecated licence table, data folders that are not packages)
    warnings = re.findall(r"^.*[A-Z]\w*Warning: .*$", out.stdout + out.stderr, flags=re.M)
    assert warnings == []
    (wheel,) = (tmp / "dist").glob("tagnav-*.whl")

    venv = tmp / "venv"
    out = _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    assert out.returncode == 0, out.stderr
    py = venv / "bin" / "python"
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp)
                   .stdout.strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (purelib / "dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    out = _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "--quiet", wheel],
               cwd=tmp, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    run_dir = tmp / "elsewhere"
    run_dir.mkdir()
    return py, venv / "bin", wheel, run_dir, env, purelib


def test_the_wheel_holds_every_module_and_the_shipped_configs(installed):
    _, _, wheel, _, _, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {p.relative_to(ROOT).as_posix() for pkg in ("gcs", "link", "estimator")
               for p in (ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts}
    assert modules - names == set(), "modules missing from the wheel (list the package in pyproject.toml)"
    shipped = {"tagnav_configs/" + p.relative_to(ROOT / "configs").as_posix()
               for p in (ROOT / "configs").rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert shipped - names == set()
    assert not any(n.startswith(("tools/", "tests/", "configs/")) for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert re.search(r"^License-Expression: BSD-3-Clause$", meta, flags=re.M), meta[:600]


def test_the_installed_package_is_what_runs(installed):
    py, _, _, run_dir, env, purelib = installed
    out = _run([py, "-c", "import json, gcs, link, estimator, tagnav_configs; "
                "print(json.dumps([m.__file__ for m in (gcs, link, estimator, tagnav_configs)]))"],
               cwd=run_dir, env=env)
    assert out.returncode == 0, out.stderr
    for f in json.loads(out.stdout):
        assert Path(f).is_relative_to(purelib) and not Path(f).is_relative_to(ROOT), f


def test_installed_check_config_init_and_demo_from_another_folder(installed):
    _, bindir, _, run_dir, env, purelib = installed
    tagnav = bindir / "tagnav"
    out = _run([tagnav, "check-config"], cwd=run_dir, env=env)
    assert out.returncode == 0, out.stderr
    assert f"{purelib / 'tagnav_configs' / 'default.toml'}: ok" in out.stdout, out.stdout
    assert "map 3 tags (tag36h11)" in out.stdout

    # the shipped default copied out keeps its relative camera and map names (the shipped files)
    (run_dir / "site.toml").write_text((purelib / "tagnav_configs" / "default.toml").read_text())
    out = _run([tagnav, "check-config", "site.toml"], cwd=run_dir, env=env)
    assert out.returncode == 0 and f"{run_dir / 'site.toml'}: ok" in out.stdout, out.stderr

    out = _run([tagnav, "init", "site"], cwd=run_dir, env=env)
    assert out.returncode == 0, out.stderr
    shutil.copytree(run_dir / "site", run_dir / "copied")
    shutil.rmtree(run_dir / "site")
    out = _run([tagnav, "check-config", run_dir / "copied" / "site.toml"], cwd=run_dir, env=env)
    assert out.returncode == 0 and "camera 856x480" in out.stdout, out.stderr

    # 3DC: the installed scenario, its camera and map, and the note on its mount error
    out = _run([tagnav, "demo", "--scenario", "3dc", "--duration", "3", "--json", "demo.json"], cwd=run_dir,
               env=env, timeout=180)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    assert "TagNav demo: 3dc, 3 s, filter tie" in out.stdout and "position RMSE" in out.stdout, out.stdout
    assert "note: 3DC's camera mount is off" in out.stdout, out.stdout
    summary = json.loads((run_dir / "demo.json").read_text())
    assert summary["vehicle"]["estimates"] > 0, summary["vehicle"]
    assert summary["vehicle"]["position_rmse_m"] < 0.2, summary["vehicle"]
    assert (run_dir / "tagnav-demo.png").stat().st_size > 10_000

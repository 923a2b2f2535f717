"""Service configuration: defaults, strict keys, errors that name file, key and expectation."""
import subprocess
import sys
from pathlib import Path

import pytest

from gcs import config as C

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path, text, name="site.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_config_is_valid_and_resolves_paths():
    cfg = C.load_config()
    assert cfg.filter.mode == "tie" and cfg.mavlink.url.startswith("udpin:127.0.0.1")
    assert cfg.resolve(cfg.camera.calibration) == ROOT / "configs" / "cameras" / "bebop2.yaml"
    assert cfg.resolve(cfg.map.file).is_file()


@pytest.mark.parametrize("text, needle", [
    ("[filter]\nmod = 'tie'\n", "filter.mod: unknown key (did you mean 'mode'?)"),
    ("[filtre]\nmode = 'tie'\n", "[filtre]: unknown section"),
    ("[filter]\nmode = 'kalman'\n", "filter.mode: got 'kalman'; expected one of 'tie', 'ekf'"),
    ("[filter]\nsigma_px = -1\n", "filter.sigma_px: -1.0 is out of range"),
    ("[filter]\nsigma_px = 'one'\n", "filter.sigma_px: got 'one'; expected a number"),
    ("[camera]\nposition = [0, 0]\n", "camera.position: got [0, 0]; expected a list of 3 numbers"),
    ("[mavlink]\norigin_lat_deg = 43.0\n", "set all three or none"),
    ("[map]\nfile = 'no/such/map.toml'\n", "map.file: file"),
    ("[bus]\nlisten = 'tcp/127.0.0.1:7447'\n", "bus.listen: got 'tcp/127.0.0.1:7447'; expected a list of strings"),
    ("[filter\n", "not valid TOML"),
])
def test_errors_name_file_key_and_expectation(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(C.ConfigError) as err:
        C.load_config(p)
    msg = str(err.value)
    assert str(p) in msg and needle in msg, msg


def test_relative_paths_resolve_against_the_config_file(tmp_path):
    (tmp_path / "cams").mkdir()
    cam = (ROOT / "configs" / "cameras" / "bebop2.yaml").read_text()
    (tmp_path / "cams" / "mine.yaml").write_text(cam)
    mp = (ROOT / "configs" / "maps" / "lab3.toml").read_text()
    (tmp_path / "m.toml").write_text(mp)
    p = _write(tmp_path, "[camera]\ncalibration = 'cams/mine.yaml'\n[map]\nfile = 'm.toml'\n")
    cfg = C.load_config(p)
    assert cfg.resolve(cfg.camera.calibration) == tmp_path / "cams" / "mine.yaml"


def test_check_config_cli(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "gcs.cli", "check-config"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    bad = _write(tmp_path, "[video]\nsorce = 'udp://127.0.0.1:5600'\n")
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "check-config", str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "video.sorce: unknown key" in out.stderr and str(bad) in out.stderr


def test_configuration_doc_is_generated_from_the_schema():
    doc = (ROOT / "docs" / "configuration.md").read_text()
    assert doc.strip() == C.markdown().strip(), "regenerate: python -m gcs.config --markdown > docs/configuration.md"

"""Service configuration: defaults, strict keys, errors that name file, key and expectation."""
import subprocess
import sys
import time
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


# --------------------------------------------------------------- what run refuses, check-config refuses
def _check_config(path):
    return subprocess.run([sys.executable, "-m", "gcs.cli", "check-config", str(path)], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


@pytest.mark.parametrize("text, needle", [
    ("[mavlink]\nurl = 'udpin:127.0.0.1:99999'\n", "mavlink.url: MAVLink url 'udpin:127.0.0.1:99999'"),
    ("[mavlink]\nurl = 'udpin:127.0.0.1'\n", "mavlink.url: MAVLink url 'udpin:127.0.0.1': expected udpin:HOST:PORT"),
    ("[mavlink]\nurl = 'udpin:14550'\n", "mavlink.url: "),
    ("[video]\nsource = 'udp://127.0.0.1:99999'\n", "video.source: video uri 'udp://127.0.0.1:99999'"),
    ("[video]\nsource = 'http://127.0.0.1:8080/stream'\n", "video.source: video uri 'http://127.0.0.1:8080/stream'"),
    ("[mavlink]\nsigning_key_file = 'key10'\n", "mavlink.signing_key_file: signing key file"),
    ("[mavlink]\nsigning_key_file = 'hex63'\n", "expected exactly 32 raw bytes or 64 hex characters"),
    ("[mavlink]\ndestinations = ['127.0.0.1:70000']\n", "mavlink.destinations[0]: MAVLink destination '127.0.0.1:70000'"),
    ("[filter]\nsigma_px = 1e3\n", "filter.sigma_px: 1000.0 is out of range"),
    ("[filter]\nsigma_px = 1e150\n", "filter.sigma_px: 1e+150 is out of range"),
])
def test_check_config_refuses_what_run_refuses(tmp_path, text, needle):
    (tmp_path / "key10").write_bytes(bytes(range(10)))
    (tmp_path / "hex63").write_text("ab" * 31 + "a\n")
    p = _write(tmp_path, text)
    with pytest.raises(C.ConfigError) as err:
        C.load_config(p)
    assert str(p) in str(err.value) and needle in str(err.value), str(err.value)


def test_a_good_signing_key_passes(tmp_path):
    (tmp_path / "key.hex").write_text("0f" * 32 + "\n")
    (tmp_path / "key.bin").write_bytes(bytes(range(32)))
    for name in ("key.hex", "key.bin"):
        C.load_config(_write(tmp_path, f"[mavlink]\nsigning_key_file = '{name}'\n"))


def test_binary_files_are_clear_errors_naming_file_and_key(tmp_path):
    (tmp_path / "bin.toml").write_bytes(b"\x00\xff\xfe\x80 binary [filter]\n")
    out = _check_config(tmp_path / "bin.toml")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert f"{tmp_path / 'bin.toml'}: not a text file" in out.stderr
    (tmp_path / "map.toml").write_bytes(bytes([0x80, 0xff]) * 100)
    (tmp_path / "cam.yaml").write_bytes(bytes([0xfe, 0x00]) * 100)
    for key, text in (("map.file", "[map]\nfile = 'map.toml'\n"), ("camera.calibration", "[camera]\ncalibration = 'cam.yaml'\n")):
        p = _write(tmp_path, text)
        out = _check_config(p)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        name = "map.toml" if key == "map.file" else "cam.yaml"
        assert f"{p}: {key}: {tmp_path / name}: not a text file" in out.stderr, out.stderr


@pytest.mark.parametrize("where, text, needle", [
    ("map", "sigma_xyz = [2.0, 0.01, 0.01]", "position sigma along x = 2 m is out of range"),
    ("map", "sigma_xyz = [0.01, 0.01, 1e3]", "position sigma along z = 1e+03 m is out of range"),
    ("map", "sigma_rot_deg = [0, 90, 0]", "rotation sigma about y = 90 deg is out of range"),
    ("camera", "fx = 1e9", "focal length fx = 1e+09 px is out of range"),
    ("camera", "fy = 1e-3", "focal length fy = 0.001 px is out of range"),
])
def test_absurd_map_and_calibration_values_are_refused_with_the_key(tmp_path, where, text, needle):
    if where == "map":
        src = (ROOT / "configs" / "maps" / "lab3.toml").read_text()
        mp = tmp_path / "m.toml"
        mp.write_text(src.split("[[tags]]", 1)[0] + f"[default_covariance]\n{text}\n\n[[tags]]" + src.split("[[tags]]", 1)[1])
        cfg = "[map]\nfile = 'm.toml'\n"
        key = "map.file"
    else:
        import re

        src = (ROOT / "configs" / "cameras" / "bebop2.yaml").read_text()
        name, value = text.split(" = ")
        m = re.search(r"camera_matrix: !!opencv-matrix.*?data: \[([^\]]*)\]", src, re.S)
        vals = [v.strip() for v in m.group(1).split(",")]
        vals[0 if name == "fx" else 4] = value
        (tmp_path / "c.yaml").write_text(src[:m.start(1)] + ", ".join(vals) + src[m.end(1):])
        cfg = "[camera]\ncalibration = 'c.yaml'\n"
        key = "camera.calibration"
    p = _write(tmp_path, cfg)
    out = _check_config(p)
    assert out.returncode == 2 and needle in out.stderr and f"{p}: {key}: " in out.stderr, out.stderr
    assert "default_covariance" in out.stderr or where == "camera"


def test_run_exits_2_for_a_config_error(tmp_path):
    p = _write(tmp_path, "[video]\nsource = 'http://127.0.0.1:8080/x'\n[bus]\nenabled = false\n")
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "run", "--config", str(p), "--duration", "5"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2 and "video.source" in out.stderr and str(p) in out.stderr, out.stderr


def _free_udp() -> int:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_a_second_service_on_the_same_mavlink_or_video_port_exits_3(tmp_path):
    mav, vid, other_mav, other_vid = (_free_udp() for _ in range(4))

    def config(name, m, v):
        return _write(tmp_path, f"[mavlink]\nurl = 'udpin:127.0.0.1:{m}'\n[video]\nsource = 'udp://127.0.0.1:{v}'\n"
                                "[bus]\nenabled = false\n[audit]\nenabled = false\n", name)

    first = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(config("a.toml", mav, vid)),
                              "--duration", "120"], stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 90
        lines = []
        while time.monotonic() < deadline:
            line = first.stderr.readline()
            lines.append(line)
            if "service started" in line or not line:
                break
        assert "service started" in lines[-1], "".join(lines)
        for name, m, v, key in (("b.toml", mav, other_vid, "mavlink.url"), ("c.toml", other_mav, vid, "video.source")):
            second = subprocess.run([sys.executable, "-m", "gcs.cli", "run", "--config", str(config(name, m, v)),
                                     "--duration", "3"], capture_output=True, text=True, timeout=120, cwd=ROOT)
            assert second.returncode == 3, second.stderr
            assert f"{key} " in second.stderr and "already in use" in second.stderr, second.stderr
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert first.returncode == 0


def test_check_config_builds_the_service_but_writes_no_recording(tmp_path):
    p = _write(tmp_path, "[service]\nrecord = 'flight.tnrec'\n")
    out = _check_config(p)
    assert out.returncode == 0 and f"{p}: ok" in out.stdout, out.stderr
    assert not (tmp_path / "flight.tnrec").exists()

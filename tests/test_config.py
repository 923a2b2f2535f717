"""Service configuration: defaults, strict keys, errors that name file, key and expectation."""
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs import config as C
from tests.helpers import free_port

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


def test_a_second_service_on_the_same_mavlink_or_video_port_exits_3(tmp_path):
    mav, vid, other_mav, other_vid = (free_port() for _ in range(4))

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


# --------------------------------------------------------------- values no site has, refused with their range
@pytest.mark.parametrize("text, needle", [
    ("[camera]\nrpy_deg = [0, 0, 1e308]\n", "camera.rpy_deg: [0, 0, 1e+308] is out of range; expected a list of 3 "
     "numbers in [-360, 360]"),
    ("[camera]\nposition = [1e300, 0, 0]\n", "camera.position: [1e+300, 0, 0] is out of range; expected a list of 3 "
     "numbers in [-10, 10]"),
    ("[map]\nyaw_deg = 1e308\n", "map.yaw_deg: 1e+308 is out of range; expected a number in [-360, 360]"),
    ("[map]\nned_offset = [0, 1e300, 0]\n", "map.ned_offset: [0, 1e+300, 0] is out of range; expected a list of 3 "
     "numbers in [-100000, 100000]"),
    ("[mavlink]\norigin_lat_deg = 43.0\norigin_lon_deg = 1.0\norigin_alt_m = 1e300\n",
     "mavlink.origin_alt_m: 1e+300 is out of range; expected a number in [-1000, 10000]"),
    ('[bus]\nros2_frame_id = "map\\nodom"\n', "bus.ros2_frame_id: got 'map\\nodom'; expected a frame name of 1-256 "
     "letters, digits"),
    ('[bus]\nros2_child_frame_id = "base link"\n', "bus.ros2_child_frame_id: got 'base link'; expected a frame name"),
    ("[service]\nvehicle_id = 'uav/1'\n", "service.vehicle_id: 'uav/1' holds '/'; expected 1-64 printable characters"),
    ("[service]\nvehicle_id = 'uav*'\n", "service.vehicle_id: 'uav*' holds '*'; expected"),
    ("[service]\nrecord = 'no/such/folder/flight.mcap'\n", "/no/such/folder' does not exist; expected a file in an "
     "existing folder"),
    ("[service]\nrecord = '/dev/full'\n", "service.record: '/dev/full': unknown recording format ''; expected a file "
     "ending in .tnrec or .mcap"),
    ("[service]\nrecord = 'adir.mcap'\n", "adir.mcap' exists and is not a regular file"),
])
def test_check_config_refuses_values_out_of_any_sites_range(tmp_path, text, needle):
    (tmp_path / "adir.mcap").mkdir()
    p = _write(tmp_path, text)
    out = _check_config(p)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert f"tagnav: error: {p}: " in out.stderr and needle in out.stderr, out.stderr




@pytest.mark.parametrize("where, old, new, needle", [
    ("map", "id = 0\nposition", "id = 0\nsize = 1e-300\nposition", "tags[0] (tag id 0).size: size 1e-300 m is out of "
     "range; expected [0.001, 100] m"),
    ("map", "id = 0\nposition", "id = 0\nsize = 1e300\nposition", "tags[0] (tag id 0).size: size 1e+300 m is out of "
     "range"),
    ("map", "position = [-1.0, 0.0, 1.5]", "position = [1e300, 0.0, 1.5]", "tags[0] (tag id 0): position [1e+300, 0, "
     "1.5] m is out of range; expected each coordinate in [-100000, 100000] m"),
    ("map", "id = 0\n", f"id = {2 ** 40}\n", f"tags[0] (tag id {2 ** 40}): tag id {2 ** 40} is out of range for "
     "tag36h11; expected 0..586"),
    ("map", "id = 0\n", "id = 5000\n", "tags[0] (tag id 5000): tag id 5000 is out of range for tag36h11; expected "
     "0..586"),
    ("camera", "data: [ 0.0030, -0.0095, 0., 0., 0. ]", "data: [ 1e10, -0.0095, 0., 0., 0. ]",
     "distortion coefficient 0 = 1e+10 is out of range; expected each in [-1000, 1000]"),
])
def test_map_and_calibration_values_out_of_range_are_refused_with_the_key(tmp_path, where, old, new, needle):
    name, src, key = (("m.toml", ROOT / "configs" / "maps" / "lab3.toml", "map.file") if where == "map" else
                      ("c.yaml", ROOT / "configs" / "cameras" / "bebop2.yaml", "camera.calibration"))
    text = src.read_text()
    assert old in text
    (tmp_path / name).write_text(text.replace(old, new, 1))
    p = _write(tmp_path, f"[{key.split('.')[0]}]\n{key.split('.')[1]} = '{name}'\n")
    out = _check_config(p)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert f"{p}: {key}: {tmp_path / name}: " in out.stderr and needle in out.stderr, out.stderr


def test_the_typed_sections_name_every_key_of_the_schema_with_its_kind():
    import typing

    from gcs import config as cfgmod

    kinds = {"str": str, "choice": str, "path": str, "int": int, "float": float, "bool": bool,
             "list[str]": list[str], "vec3": list[float]}
    assert list(cfgmod.SECTIONS) == list(cfgmod.SCHEMA)
    for section, cls in cfgmod.SECTIONS.items():
        hints = typing.get_type_hints(cls)
        assert list(hints) == list(cfgmod.SCHEMA[section]), section
        for key, opt in cfgmod.SCHEMA[section].items():
            want = kinds[opt.kind] | None if opt.optional else kinds[opt.kind]
            assert hints[key] == want, f"{section}.{key}: {hints[key]} for {opt.kind}"
    cfg = cfgmod.load_config()
    for section, cls in cfgmod.SECTIONS.items():
        assert isinstance(getattr(cfg, section), cls) and set(vars(getattr(cfg, section))) == set(cfgmod.SCHEMA[section])
    entry = typing.get_type_hints(cfgmod.CameraEntry)
    assert set(entry) == {*cfgmod.CAMERA_ENTRY, *cfgmod.CAMERA_MOUNT_KEYS, "video"}
    assert set(vars(cfg.cameras[0])) == set(entry)


def test_config_help_says_what_a_key_does_not_what_a_benchmark_measured():
    """Measured numbers live in the docs with their command (docs/configuration.md sections,
    docs/benchmarks.md), not in the help of a key."""
    import re

    from gcs.config import CAMERA_ENTRY, SCHEMA

    measured = re.compile(r"~ ?\d|\btools/|\bgave\b|\bmeasured\b|\d(\.\d+)? ?kbit/s")
    bad = [f"{section}.{key}: {opt.doc}" for section, opts in [*SCHEMA.items(), ("camera", CAMERA_ENTRY)]
           for key, opt in opts.items() if measured.search(opt.doc)]
    assert not bad, "\n".join(bad)

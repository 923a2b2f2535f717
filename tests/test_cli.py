"""The tagnav command line as a user meets it: help, one error line, one exit code per kind of error.

Each command runs as ``python -m gcs.cli ...`` in a subprocess with a timeout; its exit code and
stderr are what a user (or a systemd unit, or a script) sees.
"""
from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs import cli
from gcs.config import SCHEMA
from tests.helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "tagnav: error: "


def tagnav(*argv, timeout: float = 90.0, cwd=ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.cli", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def error_lines(out: subprocess.CompletedProcess) -> list[str]:
    return [line for line in out.stderr.splitlines() if "error" in line.lower()]


def assert_one_error(out: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    """Exit ``code``, exactly one error line, with the prefix, carrying every needle; no traceback."""
    assert out.returncode == code, (out.returncode, out.stderr)
    lines = error_lines(out)
    assert len(lines) == 1 and lines[0].startswith(PREFIX), out.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert "Traceback" not in out.stderr and "[Errno" not in out.stderr, out.stderr
    return lines[0]


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


# ------------------------------------------------------------------------------ help
def test_no_command_prints_the_help_and_exits_2():
    out = tagnav()
    assert out.returncode == 2
    assert "usage: tagnav" in out.stderr and "check-config" in out.stderr


def test_help_lists_the_exit_codes_the_commands_use():
    out = tagnav("--help")
    assert out.returncode == 0
    codes = dict(re.findall(r"^  ([0-9])  (.+)$", out.stdout, flags=re.M))
    assert sorted(codes) == ["0", "1", "2", "3"] and codes["0"] == "success"
    assert "bad usage or bad input" in codes["2"] and "cannot start" in codes["3"]
    assert (cli.EXIT_OK, cli.EXIT_FAILURE, cli.EXIT_USAGE, cli.EXIT_START) == (0, 1, 2, 3)
    from gcs import daemon

    assert (daemon.EXIT_FAILURE, daemon.EXIT_CONFIG, daemon.EXIT_START) == (cli.EXIT_FAILURE, cli.EXIT_USAGE,
                                                                          cli.EXIT_START)


def test_every_option_of_every_command_has_help():
    missing = []
    for name, parser in subparsers().items():
        for action in parser._actions:
            if action.help == argparse.SUPPRESS:
                continue
            if not (action.help or "").strip():
                missing.append(f"tagnav {name} {'/'.join(action.option_strings) or action.dest}")
    assert missing == []


def test_tags_takes_paper_size_and_montecarlo_keeps_paper_for_the_study():
    sub = subparsers()
    tags_help = sub["tags"].format_help()
    assert "--paper-size" in tags_help and not re.search(r"--paper\b(?!-)", tags_help)
    ns = cli.build_parser().parse_args(["tags", "--map", "m.toml", "--out", "o.pdf", "--paper-size", "letter"])
    assert ns.paper_size == "letter"
    ns = cli.build_parser().parse_args(["tags", "--map", "m.toml", "--out", "o.pdf", "--paper", "letter"])
    assert ns.paper_size == "letter"             # the earlier spelling still works, unlisted
    assert cli.build_parser().parse_args(["tags", "--map", "m", "--out", "o"]).paper_size == "a4"
    assert cli.build_parser().parse_args(["montecarlo", "--paper", "--out", "x"]).paper is True


def test_audit_level_defaults_to_the_config_schema():
    ns = cli.build_parser().parse_args(["audit", "flight.tnrec"])
    audit = SCHEMA["audit"]
    assert ns.level == audit["level"].default
    assert (ns.tolerance_m, ns.tolerance_deg) == (audit["tolerance_m"].default, audit["tolerance_deg"].default)


def test_an_unexpected_failure_is_exit_1_with_the_traceback_and_the_one_line(monkeypatch, capsys):
    import types

    boom = types.ModuleType("tagnav_test_boom")
    boom.configure = lambda parser: None
    boom.run = lambda args: {}["missing"]              # a bug: KeyError
    monkeypatch.setitem(sys.modules, "tagnav_test_boom", boom)
    monkeypatch.setitem(cli.COMMANDS, "boom", ("tagnav_test_boom", "fails"))
    assert cli.main(["boom"]) == cli.EXIT_FAILURE
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == f"{PREFIX}unexpected KeyError in 'boom': 'missing'"


# ------------------------------------------------------------------------------ check-config
def test_check_config_takes_config_like_run_and_record(tmp_path):
    default = ROOT / "configs" / "default.toml"
    for argv in (["check-config", default], ["check-config", "--config", default]):
        out = tagnav(*argv)
        assert out.returncode == 0 and f"{default}: ok" in out.stdout, out.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[video]\nsorce = 'udp://127.0.0.1:5600'\n")
    assert_one_error(tagnav("check-config", "--config", bad), 2, str(bad), "video.sorce", "did you mean 'source'")
    assert_one_error(tagnav("check-config", default, "--config", bad), 2, "two config files")


# ------------------------------------------------------------------------------ one error line, one exit code
def test_a_missing_file_is_exit_2_naming_it_in_every_command(tmp_path):
    missing = tmp_path / "nowhere" / "missing"
    cases = [
        ("replay", f"{missing}.tnrec"),
        ("audit", f"{missing}.tnrec"),
        ("check-config", f"{missing}.toml"),
        ("check-config", "--config", f"{missing}.toml"),
        ("run", "--config", f"{missing}.toml"),
        ("record", "--config", f"{missing}.toml", "--out", tmp_path / "x.tnrec"),
        ("tags", "--map", f"{missing}.toml", "--out", tmp_path / "x.pdf"),
    ]
    for argv in cases:
        out = tagnav(*argv)
        line = assert_one_error(out, 2, str(missing))
        assert "no such file" in line.lower(), line


def test_a_bad_scenario_is_the_same_exit_2_and_line_in_demo_and_fake_vehicle():
    lines = [assert_one_error(tagnav(cmd, "--scenario", "nope", "--duration", "1"), 2, "scenario 'nope'")
             for cmd in ("demo", "fake-vehicle")]
    assert lines[0] == lines[1]


@pytest.mark.parametrize("duration", ["-5", "0", "nan", "soon"])
def test_demo_refuses_a_duration_that_is_not_above_zero(duration):
    out = tagnav("demo", "--duration", duration, "--plot", "")
    assert_one_error(out, 2, "demo: argument --duration", duration)
    assert "usage: tagnav demo" in out.stderr


@pytest.mark.parametrize("cmd", [("run",), ("record", "--out", "never.mcap")])
def test_run_and_record_refuse_a_duration_that_is_not_above_zero(cmd, tmp_path):
    out = tagnav(*cmd, "--duration", "-3", cwd=tmp_path)
    assert_one_error(out, 2, f"{cmd[0]}: argument --duration", "-3")
    assert not (tmp_path / "never.mcap").exists()


def test_usage_errors_carry_the_prefix_and_the_command():
    assert_one_error(tagnav("tags", "--out", "x.pdf"), 2, "tags: ", "--map")
    assert_one_error(tagnav("montecarlo", "--out", "x", "--filters", "nope"), 2, "--filters", "nope")
    assert_one_error(tagnav("nosuchcommand"), 2, "invalid choice: 'nosuchcommand'")


def test_a_typo_in_a_map_key_gets_a_did_you_mean(tmp_path):
    m = tmp_path / "map.toml"
    m.write_text('family = "tag36h11"\ndefault_size = 0.16\n\n[[tags]]\nid = 0\npostion = [0, 0, 1]\n'
                 'rpy_deg = [90, 0, 0]\n')
    assert_one_error(tagnav("tags", "--map", m, "--out", tmp_path / "t.pdf"), 2,
                     str(m), "postion", "did you mean 'position'")
    m.write_text('famly = "tag36h11"\n')
    assert_one_error(tagnav("tags", "--map", m, "--out", tmp_path / "t.pdf"), 2, "famly", "did you mean 'family'")


# ------------------------------------------------------------------------------ the bus commands
def test_echo_without_a_service_says_so_and_exits_3():
    port = free_port()                  # nothing listens there
    out = tagnav("echo", "--connect", f"tcp/127.0.0.1:{port}", "pose", timeout=60)
    assert_one_error(out, 3, f"tcp/127.0.0.1:{port}", "is the service running")
    assert ".rs:" not in out.stderr and ".cargo" not in out.stderr, out.stderr
    # peer mode with no endpoint: nobody can reach it; it gives up after --wait
    out = tagnav("echo", "--wait", "1", "pose", timeout=60)
    assert_one_error(out, 3, "no Zenoh session reachable within 1 s", "--connect")


@pytest.mark.parametrize("endpoint", ["nonsense/xyz", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "127.0.0.1:7447"])
def test_echo_and_router_refuse_a_malformed_endpoint_with_exit_2(endpoint):
    assert_one_error(tagnav("echo", "--connect", endpoint, timeout=60), 2, "echo: argument --connect", endpoint)


def test_a_port_in_use_is_exit_3_for_the_router_and_echo():
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        for argv in (["router", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "1"],
                     ["echo", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "1"]):
            out = tagnav(*argv, timeout=60)
            assert_one_error(out, 3, f"tcp/127.0.0.1:{port}")
            assert ".rs:" not in out.stderr, out.stderr


def test_a_port_in_use_is_exit_3_for_the_service_too(tmp_path):
    cfg = tmp_path / "site.toml"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{port}"\n'
                       f'[video]\nsource = "udp://127.0.0.1:{free_port()}"\n'
                       f'[camera]\ncalibration = "{ROOT}/configs/cameras/bebop2.yaml"\n'
                       f'[map]\nfile = "{ROOT}/configs/maps/lab3.toml"\n[bus]\nenabled = false\n')
        out = tagnav("run", "--config", cfg, "--duration", "5", timeout=60)
    # the service reports through its log (service.log_format), the exit code is the shared one
    assert out.returncode == 3 and f"cannot start: mavlink.url 'udpin:127.0.0.1:{port}'" in out.stderr, out.stderr


def test_run_on_a_video_file_that_is_not_video_exits_2_naming_the_file(tmp_path):
    """The only video source a file that ends in error: ``run`` stops at once (not at the end
    of ``--duration``) and exits 2 with the file and the fault named, not 0."""
    clip = tmp_path / "clip.mp4"
    clip.write_text("not a video\n" * 1000)
    cfg = tmp_path / "site.toml"
    cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{free_port()}"\n'
                   f'[video]\nsource = "file:{clip}"\n'
                   f'[camera]\ncalibration = "{ROOT}/configs/cameras/bebop2.yaml"\n'
                   f'[map]\nfile = "{ROOT}/configs/maps/lab3.toml"\n[bus]\nenabled = false\n[audit]\nenabled = false\n')
    out = tagnav("run", "--config", cfg, "--duration", "60", timeout=50)
    assert out.returncode == 2, (out.returncode, out.stderr)
    line = next((x for x in out.stderr.splitlines() if "no usable video" in x), "")
    assert f"file {clip}: cannot open as video" in line, out.stderr
    assert "Traceback" not in out.stderr, out.stderr


# ------------------------------------------------------------------------------ demo summary
def test_demo_summary_never_shows_more_than_all_frames():
    from gcs.demo import summary_table

    vehicle = dict(estimates=52, estimate_ratio=0.58, frames_sent=90, first_estimate_t=1.2,
                   estimate_ratio_after_init=1.04)
    service = dict(estimates_sent=52, video={}, core=dict(tags_used=3, tags_gated=0, tags_unknown=0),
                   state="tracking", reset_counter=0)
    res = dict(vehicle=vehicle, service=service, scenario="sls", mode="tie", install=None)
    row = next(line for line in summary_table(res).splitlines() if "frames with one after it" in line)
    assert row.rstrip().endswith("1.2 s / 100%"), row
    vehicle["estimate_ratio_after_init"] = 0.875
    row = next(line for line in summary_table(res).splitlines() if "frames with one after it" in line)
    assert row.rstrip().endswith("/ 88%"), row
    vehicle["estimate_ratio"] = 1.04
    row = next(line for line in summary_table(res).splitlines() if "estimates sent / received" in line)
    assert "(100 % of 90 frames)" in row, row


# ------------------------------------------------------------------------------ demo plot and notes
def test_demo_plot_marks_state_changes_and_faults_and_sets_y_after_the_start_up(tmp_path):
    from gcs.demo import plot, state_changes

    t = np.arange(0.0, 20.0, 1 / 25)
    rng = np.random.default_rng(1)
    truth = np.zeros((t.size, 3))
    est = truth + rng.normal(0.0, 0.003, truth.shape)
    sigma = np.where(t[:, None] < 1.0, 0.5, 0.004) * np.ones((1, 3))      # 1 m wide 2-sigma band at start
    usec = (t * 1e6 + 7.5e6).astype(int).tolist()                          # vehicle clock = flight time + 7.5 s
    log = [(int(7.5e6 + 0.1e6), "waiting_for_link -> initializing: autopilot heartbeat and time sync"),
           (int(7.5e6 + 8.1e6), "tracking -> coasting: no video"),
           (int(7.5e6 + 10.1e6), "coasting -> lost: coasting for 2.0 s > filter.max_coast_s"), (None, "x -> y")]
    states = state_changes(log, dict(t=t.tolist(), usec=usec))
    assert [round(s, 3) for s, _ in states] == [0.1, 8.1, 10.1]
    res = dict(trace=dict(t=t.tolist(), est=est.tolist(), truth=truth.tolist(), sigma=sigma.tolist()),
               scenario="faults", mode="tie", states=states)
    png = tmp_path / "flight.png"
    shown = plot(res, str(png))
    assert png.stat().st_size > 10_000
    # configs/scenarios/faults.toml: video 8-11 s, telemetry 14-15.5 s, tag 2 moved at 18 s
    assert shown["marks"] == ["→ initializing", "video dropout", "→ coasting", "→ lost", "telemetry lost",
                              "tag 2 moved"], shown["marks"]
    assert abs(shown["settled_s"] - 1.0) < 0.05
    for lo, hi in shown["ylim_cm"]:        # the settled errors (<= ~1.2 cm) and 2-sigma (0.8 cm), not 100 cm
        assert lo == -hi and 0.9 < hi < 3.0, shown["ylim_cm"]


def test_demo_note_on_a_mount_error_the_filter_is_not_told():
    from gcs.demo import mount_note
    from link.fakevehicle.scenario import load_scenario

    sc = load_scenario("3dc")
    note = mount_note(sc, None)
    assert note is not None and "\n" not in note
    for needle in ("3DC", "[1, -0.5, 1] cm", "[0.5, -1, 0.5] deg", "filter is not told", "2 sigma",
                   "docs/design/results.md"):
        assert needle in note, (needle, note)
    assert mount_note(sc, "all-high") is None        # a perturbed map: the numbers say something else
    assert mount_note(load_scenario("sls"), None) is None


# ------------------------------------------------------------------------------ init, a copied default
def in_process(capsys, *argv) -> subprocess.CompletedProcess:
    """``tagnav ARGV`` through cli.main in this process (no interpreter start-up), as a
    CompletedProcess for assert_one_error."""
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(argv, code, out.out, out.err)


def test_init_writes_a_site_folder_that_validates_where_it_is_and_copied(tmp_path, capsys, monkeypatch):
    site = tmp_path / "site"
    out = in_process(capsys, "init", site)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in site.iterdir()) == ["camera.yaml", "map.toml", "site.toml"]
    text = (site / "site.toml").read_text()
    assert 'calibration = "camera.yaml"' in text and 'file = "map.toml"' in text
    out = in_process(capsys, "check-config", site / "site.toml")
    assert out.returncode == 0 and f"{site / 'site.toml'}: ok" in out.stdout, out.stderr
    moved = tmp_path / "elsewhere" / "site"
    moved.parent.mkdir()
    site.rename(moved)
    monkeypatch.chdir(moved)
    out = in_process(capsys, "check-config", "site.toml")
    assert out.returncode == 0 and "camera 856x480" in out.stdout and "map 3 tags" in out.stdout, out.stderr
    (moved / "map.toml").unlink()                   # the copy's own files are what it uses
    assert_one_error(in_process(capsys, "check-config", "site.toml"), 2, "map.file", "map.toml")
    assert_one_error(in_process(capsys, "init", moved), 2, str(moved / "site.toml"), "exists", "--force")
    assert in_process(capsys, "init", moved, "--force").returncode == 0 and (moved / "map.toml").is_file()


def test_a_copied_default_config_finds_the_shipped_camera_and_map(tmp_path, capsys, monkeypatch):
    (tmp_path / "site.toml").write_text((ROOT / "configs" / "default.toml").read_text())
    monkeypatch.chdir(tmp_path)
    out = in_process(capsys, "check-config", "site.toml")
    assert out.returncode == 0 and "map 3 tags (tag36h11)" in out.stdout, out.stderr


def test_run_refuses_a_duration_that_is_not_above_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(["run", "--duration", "-5"])
    assert exc.value.code == 2 and "run: argument --duration: -5 must be a number above 0" in capsys.readouterr().err


def test_the_systemd_unit_runs_tagnav_with_options_it_takes():
    """configs/tagnav.service: its ExecStart is a ``tagnav run`` that the CLI parses (a typo in
    the unit would stop the service at boot), keeps reset_counter in the unit's StateDirectory, and
    it restarts a crash but not a configuration error."""
    import configparser
    import shlex

    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str   # systemd keys are case-sensitive
    unit.read(Path(__file__).resolve().parents[1] / "configs" / "tagnav.service")
    svc = unit["Service"]
    argv = shlex.split(svc["ExecStart"])
    assert Path(argv[0]).name == "tagnav" and argv[1] == "run", argv
    ns = cli.build_parser("run").parse_args(argv[1:])
    assert ns.state is not None and Path(ns.state).parent == Path("/var/lib") / svc["StateDirectory"], ns.state
    assert svc["Restart"] == "on-failure" and svc["RestartPreventExitStatus"] == str(cli.EXIT_USAGE)

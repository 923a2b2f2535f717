"""Zenoh bus between real sessions on explicit 127.0.0.1 endpoints (no scouting)."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from link.bus import Bus, BusConfig, BusError, encode_json, loopback_config, router_session
from tests.helpers import free_port, wait_for


@pytest.fixture
def pair():
    port = free_port()
    a = Bus(loopback_config(listen_port=port), "uav1")
    b = Bus(loopback_config(connect_ports=[port]), "gcs")
    yield a, b
    a.close()
    b.close()


def test_publish_subscribe_json_and_bytes(pair):
    a, b = pair
    got = []
    b.subscribe("tagnav/v1/uav1/**", lambda k, p: got.append((k, p)))
    time.sleep(0.2)  # let the subscription propagate
    cov = np.eye(6) * 1e-4
    for _ in range(50):  # until the route is up; then exactly what was sent arrives
        a.publish("pose", {"time_us": 123, "T_vi": np.eye(4), "covariance": cov})
        if wait_for(lambda: got, 0.05):
            break
    a.publish_bytes("video", b"\x01\x02", "application/octet-stream")
    assert wait_for(lambda: any(k.endswith("/video") for k, _ in got))
    key, pose = got[0]
    assert key == "tagnav/v1/uav1/pose"
    assert pose["schema"] == "tagnav/pose/1" and pose["time_us"] == 123
    assert abs(pose["stamp"] - time.time()) < 5
    assert np.allclose(pose["covariance"], cov) and np.allclose(pose["T_vi"], np.eye(4))
    assert ("tagnav/v1/uav1/video", b"\x01\x02") in got


def test_query_and_queryable_errors(pair):
    a, b = pair
    a.serve("status", lambda: {"state": "tracking", "frames": 7})
    a.serve("map", lambda: (_ for _ in ()).throw(ValueError("tag map not loaded")))
    assert wait_for(lambda: b.query("tagnav/v1/uav1/status", timeout=0.5), 10.0)
    ((key, status),) = b.query("tagnav/v1/uav1/status", timeout=1.0)
    assert key == "tagnav/v1/uav1/status" and status["state"] == "tracking" and status["schema"] == "tagnav/status/1"
    with pytest.raises(BusError, match="tag map not loaded"):
        b.query("tagnav/v1/uav1/map", timeout=1.0)
    assert b.query("tagnav/v1/nobody/status", timeout=0.3) == []
    assert a.counters["query_errors"] == 1


def test_liveliness_token_appears_and_vanishes_with_the_session():
    port = free_port()
    watcher = Bus(loopback_config(listen_port=port), "gcs")
    events = []
    watcher.watch_liveliness("tagnav/v1/*/alive/**", lambda k, alive: events.append((k, alive)))
    service = Bus(loopback_config(connect_ports=[port]), "uav7")
    try:
        service.liveliness_token("service")
        assert wait_for(lambda: ("tagnav/v1/uav7/alive/service", True) in events)
        service.close()  # a crashed or stopped service drops its token
        assert wait_for(lambda: ("tagnav/v1/uav7/alive/service", False) in events)
    finally:
        service.close()
        watcher.close()


def test_liveliness_history_reports_tokens_declared_before_watching(pair):
    a, b = pair
    a.liveliness_token("service")
    time.sleep(0.2)
    events = []
    b.watch_liveliness("tagnav/v1/uav1/alive/*", lambda k, alive: events.append((k, alive)))
    assert wait_for(lambda: ("tagnav/v1/uav1/alive/service", True) in events)


def test_router_relays_between_two_clients():
    port = free_port()
    router = router_session([f"tcp/127.0.0.1:{port}"], extra={"scouting": {"gossip": {"enabled": False}}})
    c1 = Bus(loopback_config(mode="client", connect_ports=[port]), "uav1")
    c2 = Bus(loopback_config(mode="client", connect_ports=[port]), "gcs")
    try:
        got = []
        c2.subscribe("tagnav/v1/*/telemetry", lambda k, p: got.append(p))
        c1.serve("status", lambda: {"ok": True})
        for _ in range(60):
            c1.publish("telemetry", {"n": 1})
            if wait_for(lambda: got, 0.05):
                break
        assert got and got[0]["n"] == 1 and got[0]["schema"] == "tagnav/telemetry/1"
        assert wait_for(lambda: c2.query("tagnav/v1/uav1/status", timeout=0.5), 10.0)
        assert str(router.zid()) in {str(z) for z in c1.session.info.routers_zid()}
    finally:
        c1.close()
        c2.close()
        router.close()


def test_bad_payloads_are_counted_not_raised(pair):
    a, b = pair
    got = []
    b.subscribe("tagnav/v1/uav1/status", lambda k, p: got.append(p))
    time.sleep(0.2)
    for _ in range(50):
        a.session.put("tagnav/v1/uav1/status", b"{not json", encoding="application/json")
        a.publish("status", {"ok": 1})
        if wait_for(lambda: got, 0.05):
            break
    assert got and b.counters["bad_payloads"] >= 1


def test_zenoh_video_source_receives_published_images():
    from link.video import open_video, pack_image

    port = free_port()
    pub = Bus(loopback_config(listen_port=port), "uav1")
    sub = Bus(loopback_config(connect_ports=[port]), "gcs")
    img = (np.arange(480 * 856) % 251).astype(np.uint8).reshape(480, 856)
    try:
        with open_video("zenoh:tagnav/v1/uav1/video", bus=sub, max_age_ms=1e9) as src:
            time.sleep(0.2)
            f = None
            for i in range(50):
                data, enc = pack_image(img, 1_000_000 + i, i, jpeg_quality=None)
                pub.publish_bytes("video", data, enc)
                f = src.latest(0.05)
                if f is not None:
                    break
        assert f is not None and (f.image == img).all()
        assert 1_000_000 <= f.capture_time_us < 1_000_050
    finally:
        pub.close()
        sub.close()


def test_config_validation_and_passthrough():
    cfg = BusConfig(mode="client", connect=["tls/127.0.0.1:7447"], tls={"root_ca_certificate": "ca.pem"},
                    user="uav", password="secret", extra={"transport": {"link": {"tx": {"lease": 5000}}}})
    z = cfg.to_zenoh_json()
    assert z["transport"]["link"]["tls"]["root_ca_certificate"] == "ca.pem"
    assert z["transport"]["link"]["tx"]["lease"] == 5000  # merged, not replacing tls
    assert z["transport"]["auth"]["usrpwd"] == {"user": "uav", "password": "secret"}
    assert z["scouting"]["multicast"]["enabled"] is False
    with pytest.raises(ValueError, match="mode"):
        BusConfig(mode="mesh").to_zenoh_json()
    with pytest.raises(ValueError, match="listen"):
        BusConfig(listen="tcp/127.0.0.1:1").to_zenoh_json()
    with pytest.raises(ValueError, match=r"bus\.toml.*unknown key"):
        BusConfig.from_dict({"mode": "peer", "endpoints": []}, "bus.toml [bus]")
    with pytest.raises(BusError, match="NaN"):
        encode_json("pose", {"x": float("nan")})
    with pytest.raises(ValueError, match="vehicle_id"):
        Bus(BusConfig(), "a/b")
    with pytest.raises(BusError, match="@"):
        Bus.key(type("B", (), {"vehicle_id": "x"})(), "@admin")
    assert json.loads(encode_json("detections", {"ids": np.array([1, 2])}))["ids"] == [1, 2]


def test_close_is_bounded_and_idempotent():
    b = Bus(loopback_config(listen_port=free_port()), "uav1")
    b.subscribe("pose", lambda k, p: None)
    t = time.monotonic()
    b.close(timeout=2.0)
    b.close()
    assert time.monotonic() - t < 2.5 and b.session.is_closed()


def _tagnav(*argv: str):
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "gcs.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_echo_cli_prints_samples_from_the_bus():
    port = free_port()
    pub = Bus(loopback_config(listen_port=port), "uav1")
    proc = _tagnav("echo", "--vehicle", "uav1", "pose", "--connect", f"tcp/127.0.0.1:{port}",
                   "--count", "2", "--duration", "20")
    try:
        deadline = time.monotonic() + 20
        while proc.poll() is None and time.monotonic() < deadline:
            pub.publish("pose", {"time_us": 42})
            pub.publish("status", {"state": "x"})  # another topic: must not be printed
            time.sleep(0.05)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
        pub.close()
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 2
    for line in lines:
        key, body = line.split(" ", 1)
        assert key == "tagnav/v1/uav1/pose" and json.loads(body)["time_us"] == 42


def test_router_cli_lets_two_clients_meet():
    port = free_port()
    proc = _tagnav("router", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "20")
    c1 = c2 = None
    try:
        assert proc.stdout.readline().startswith("router ")  # the session is up
        c1 = Bus(loopback_config(mode="client", connect_ports=[port]), "uav1")
        c2 = Bus(loopback_config(mode="client", connect_ports=[port]), "gcs")
        c1.serve("status", lambda: {"up": True})
        assert wait_for(lambda: c2.query("tagnav/v1/uav1/status", timeout=0.5), 5.0)
    finally:
        for c in (c1, c2):
            if c is not None:
                c.close()
        proc.terminate()
        proc.communicate(timeout=5)


def test_echo_cli_reports_a_bad_endpoint():
    proc = _tagnav("echo", "--connect", "nonsense/xyz", "--duration", "1")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 2 and "tagnav: error: echo: argument --connect" in err

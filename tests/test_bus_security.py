"""Securing the Zenoh bus, with real sessions on 127.0.0.1: no listener unless one is given,
TLS with a certificate generated here, user/password authentication, a Zenoh config file,
and status/map queries answered only by the vehicle's own session."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.config import ConfigError, bus_config, load_config
from link.bus import Bus, BusConfig, BusError, loopback_config, router_session
from tests.helpers import free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]


def listening_tcp() -> set[tuple[str, int]]:
    """(address, port) of the TCP sockets this process listens on (Zenoh's threads included)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = set()
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:
                    addr, port = cols[1].split(":")
                    out.add((addr, int(port, 16)))
    return out


def _config(tmp_path, bus_toml: str, name: str = "site.toml"):
    p = tmp_path / name
    p.write_text("[bus]\n" + bus_toml)
    return load_config(p)


# ------------------------------------------------------------------ listen nowhere by default
def test_a_session_without_listen_endpoints_listens_nowhere(tmp_path):
    before = listening_tcp()
    cfg = _config(tmp_path, "listen = []\n")
    bus = Bus(bus_config(vars(cfg.bus), cfg.resolve), "uav1")
    try:
        time.sleep(0.3)
        assert listening_tcp() - before == set()
    finally:
        bus.close()
    port = free_port()
    bus = Bus(loopback_config(listen_port=port), "uav1")
    try:
        assert wait_for(lambda: listening_tcp() - before == {("0100007F", port)}, 3.0), listening_tcp() - before
    finally:
        bus.close()


# ------------------------------------------------------------------ TLS
@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a certificate for 127.0.0.1 signed by it, a client certificate, and a stranger CA."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("pki")

    def ossl(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    for ca in ("ca", "stranger"):
        ossl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem",
             "-days", "2", "-subj", f"/CN=tagnav-test-{ca}")
    (d / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name, ca in (("vehicle", "ca"), ("gcs", "ca"), ("impostor", "stranger")):
        ossl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
             "-subj", f"/CN={name}")
        ossl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", "san.cnf")
    return d


def _roundtrip(server: Bus, client: Bus) -> bool:
    got = []
    client.subscribe("tagnav/v1/uav1/pose", lambda k, p: got.append(p))
    server.serve("status", lambda: {"up": True})
    for _ in range(100):
        server.publish("pose", {"time_us": 7})
        if wait_for(lambda: got, 0.05):
            break
    ok = wait_for(lambda: client.query("tagnav/v1/uav1/status", timeout=0.5), 5.0)
    return bool(got) and got[0]["time_us"] == 7 and ok


def test_tls_session_from_the_service_config(tmp_path, pki):
    port = free_port()
    cfg = _config(tmp_path, f'listen = ["tls/127.0.0.1:{port}"]\ntls_root_ca = "{pki}/ca.pem"\n'
                            f'tls_certificate = "{pki}/vehicle.pem"\ntls_private_key = "{pki}/vehicle.key"\n')
    server = Bus(bus_config(vars(cfg.bus), cfg.resolve), "uav1")
    try:
        client = Bus(BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"],
                               tls={"root_ca_certificate": str(pki / "ca.pem")}), "gcs")
        try:
            assert _roundtrip(server, client)
        finally:
            client.close()
        # a client that does not trust our CA, and a plain TCP client, do not get in
        for bad in (BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"],
                              tls={"root_ca_certificate": str(pki / "stranger.pem")}),
                    BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])):
            with pytest.raises(BusError, match="cannot open Zenoh session"):
                Bus(bad, "evil").close()
    finally:
        server.close()


def test_mutual_tls_refuses_a_client_without_a_certificate_of_our_ca(tmp_path, pki):
    port = free_port()
    cfg = _config(tmp_path, f'listen = ["tls/127.0.0.1:{port}"]\ntls_root_ca = "{pki}/ca.pem"\n'
                            f'tls_certificate = "{pki}/vehicle.pem"\ntls_private_key = "{pki}/vehicle.key"\n'
                            "tls_mutual = true\n")
    server = Bus(bus_config(vars(cfg.bus), cfg.resolve), "uav1")
    try:
        def client(name):
            tls = {"root_ca_certificate": str(pki / "ca.pem"), "enable_mtls": True}
            if name:
                tls.update(connect_certificate=str(pki / f"{name}.pem"), connect_private_key=str(pki / f"{name}.key"))
            return Bus(BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"], tls=tls), "gcs")

        good = client("gcs")
        try:
            assert _roundtrip(server, good)
        finally:
            good.close()
        for name in (None, "impostor"):
            with pytest.raises(BusError):
                client(name).close()
    finally:
        server.close()


@pytest.mark.parametrize("toml, needle", [
    ('listen = ["tcp/127.0.0.1:7447"]\ntls_root_ca = "{pki}/ca.pem"\n', "bus.listen: 'tcp/127.0.0.1:7447' is not encrypted"),
    ('tls_certificate = "{pki}/vehicle.pem"\ntls_root_ca = "{pki}/ca.pem"\n', "bus.tls_private_key: "),
    ('tls_root_ca = "{pki}/san.cnf"\n', "is not PEM"),
    ('tls_root_ca = "{pki}/nope.pem"\n', "bus.tls_root_ca: file"),
    ('user = "uav"\n', "bus.password: user and password go together"),
    ('session_id = "0abc"\n', "bus.session_id: got '0abc'"),
    ('config_file = "{pki}/ca.pem"\n', "bus.config_file: "),
    ('config_file = "{pki}/z.json5"\nlisten = ["tcp/127.0.0.1:7447"]\n', "bus.listen: set while bus.config_file"),
])
def test_bus_config_errors_name_the_key(tmp_path, pki, toml, needle):
    (pki / "z.json5").write_text('{mode: "peer"}')
    with pytest.raises(ConfigError) as err:
        _config(tmp_path, toml.format(pki=pki))
    assert needle in str(err.value) and "site.toml" in str(err.value), str(err.value)


# ------------------------------------------------------------------ user / password
def test_user_password_authentication(tmp_path):
    port = free_port()
    (tmp_path / "users.txt").write_text("gcs:s3cret\n")
    cfg = _config(tmp_path, f'mode = "router"\nlisten = ["tcp/127.0.0.1:{port}"]\nusers_file = "users.txt"\n'
                            'user = "uav1"\npassword = "uavpw"\n')
    server = Bus(bus_config(vars(cfg.bus), cfg.resolve), "uav1")
    try:
        good = Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user="gcs", password="s3cret"), "gcs")
        try:
            assert _roundtrip(server, good)
        finally:
            good.close()
        for user, password in (("gcs", "wrong"), (None, None)):
            with pytest.raises(BusError):
                Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user=user, password=password),
                    "evil").close()
    finally:
        server.close()


def test_a_zenoh_config_file_is_the_session_configuration(tmp_path):
    port = free_port()
    server = Bus(loopback_config(listen_port=port), "uav1")
    try:
        zf = tmp_path / "zenoh.json5"
        zf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                  "scouting": {"multicast": {"enabled": False}}}))
        cfg = _config(tmp_path, f'config_file = "{zf.name}"\n')
        client = Bus(bus_config(vars(cfg.bus), cfg.resolve), "gcs")
        try:
            assert _roundtrip(server, client)
        finally:
            client.close()
    finally:
        server.close()


# ------------------------------------------------------------------ who answers for the vehicle
@pytest.fixture
def fleet():
    port = free_port()
    router = router_session([f"tcp/127.0.0.1:{port}"])
    sessions = [Bus(loopback_config(mode="client", connect_ports=[port]), v) for v in ("uav1", "uav1", "gcs")]
    yield port, sessions
    for s in sessions:
        s.close()
    router.close()


def test_only_the_vehicles_own_session_answers_its_queries(fleet):
    port, (vehicle, impostor, gcs) = fleet
    vehicle.serve("status", lambda: {"state": "tracking", "bus": vehicle.info()})
    impostor.serve("status", lambda: {"state": "lost"})
    assert vehicle.info()["zid"] == str(vehicle.session.zid()) != impostor.zid
    key = "tagnav/v1/uav1/status"
    # both queryables are reachable: an unchecked query may get either answer

    def both_reached() -> bool:
        try:
            return len(gcs.query(key, timeout=0.5, replier=vehicle.zid)) == 1 and gcs.counters["foreign_replies"] > 0
        except BusError:  # the impostor's queryable reached the router before the vehicle's
            return False

    assert wait_for(both_reached, 10.0)
    for _ in range(5):
        ((k, status),) = gcs.query(key, timeout=1.0, replier=vehicle.zid)
        assert k == key and status["state"] == "tracking" and status["bus"]["zid"] == vehicle.zid
    vehicle.close()  # the vehicle is gone: only the impostor is left, and it is not believed

    def impostor_refused() -> bool:
        try:
            gcs.query(key, timeout=0.5, replier=vehicle.zid)
        except BusError as exc:
            return f"reply from session {impostor.zid} ignored" in str(exc)
        return False

    assert wait_for(impostor_refused, 10.0)

    # tagnav echo --query checks the replier the same way
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "echo", "--vehicle", "uav1", "--query", "status",
                          "--zid", vehicle.zid, "--connect", f"tcp/127.0.0.1:{port}", "--duration", "3"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 1 and '"lost"' not in out.stdout and "ignored" in out.stderr, (out.stdout, out.stderr)
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "echo", "--vehicle", "uav1", "--query", "status",
                          "--zid", impostor.zid, "--connect", f"tcp/127.0.0.1:{port}", "--duration", "5"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0 and '"state":"lost"' in out.stdout, out.stderr


def test_a_fixed_session_id_is_the_zid(tmp_path):
    cfg = _config(tmp_path, 'session_id = "7a6e"\n')
    bus = Bus(bus_config(vars(cfg.bus), cfg.resolve), "uav1")
    try:
        assert bus.zid == "7a6e" and bus.info()["zid"] == "7a6e"
    finally:
        bus.close()


def test_router_cli_with_users_file_admits_only_those_users(tmp_path):
    port = free_port()
    (tmp_path / "users.txt").write_text("uav1:pw1\ngcs:pw2\n")
    proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "router", "--listen", f"tcp/127.0.0.1:{port}",
                             "--users-file", str(tmp_path / "users.txt"), "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    sessions = []
    try:
        assert proc.stdout.readline().startswith("router "), proc.stderr.read()

        def client(vid, user, password):
            b = Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user=user, password=password), vid)
            sessions.append(b)
            return b

        vehicle, gcs = client("uav1", "uav1", "pw1"), client("gcs", "gcs", "pw2")
        vehicle.serve("status", lambda: {"up": True})
        assert wait_for(lambda: gcs.query("tagnav/v1/uav1/status", timeout=0.5, replier=vehicle.zid), 10.0)
        for user, password in (("gcs", "pw1"), (None, None)):
            with pytest.raises(BusError):
                client("evil", user, password)
    finally:
        for b in sessions:
            b.close()
        proc.terminate()
        proc.communicate(timeout=10)


def test_the_service_opens_its_bus_from_the_config_with_tls_and_a_pinned_id(tmp_path, pki):
    """The service's own session: TLS from [bus], its fixed id in the status, and a consumer
    that pins that id gets the service's answer."""
    from gcs.service import Service

    port = free_port()
    cfg = _config(tmp_path, f'listen = ["tls/127.0.0.1:{port}"]\ntls_root_ca = "{pki}/ca.pem"\n'
                            f'tls_certificate = "{pki}/vehicle.pem"\ntls_private_key = "{pki}/vehicle.key"\n'
                            'session_id = "7a6e"\n[service]\nvehicle_id = "uav1"\n[audit]\nenabled = false\n')
    svc = Service(cfg)
    svc._start_bus()
    assert svc.bus is not None, svc.errors
    consumer = Bus(BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"],
                             tls={"root_ca_certificate": str(pki / "ca.pem")}), "gcs")
    try:
        alive = []
        consumer.watch_liveliness("tagnav/v1/uav1/alive/**", lambda k, a: alive.append((k, a)))
        assert wait_for(lambda: consumer.query("tagnav/v1/uav1/status", timeout=0.5, replier="7a6e"), 10.0)
        ((_, status),) = consumer.query("tagnav/v1/uav1/status", timeout=1.0, replier="7a6e")
        assert status["bus"]["zid"] == "7a6e" and status["state"] == "waiting_for_link"
        assert wait_for(lambda: ("tagnav/v1/uav1/alive/service", True) in alive)
    finally:
        consumer.close()
        svc.stop(timeout=2.0)


def test_the_vehicle_notices_another_session_answering_for_it_and_says_so_once(fleet):
    port, (vehicle, impostor, gcs) = fleet
    vehicle.serve("status", lambda: {"state": "tracking"})
    reports = []
    vehicle.guard(every_s=0.2, on_impostor=reports.append)
    time.sleep(0.5)
    assert reports == [] and vehicle.info()["impostors"] == []  # alone on its keys: nothing to say
    impostor.serve("status", lambda: {"state": "lost"})
    assert wait_for(lambda: vehicle.info()["impostors"] == [impostor.zid], 10.0)
    assert wait_for(lambda: vehicle.info()["impostor_replies"] >= 3, 10.0)
    assert len(reports) == 1 and impostor.zid in reports[0] and "tagnav/v1/uav1/status" in reports[0]

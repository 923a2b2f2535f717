"""The [bus] table: its values as a ``link.bus.BusConfig`` and the checks of the table as a
whole (TLS and auth keys that belong together, endpoints, ROS 2 names, the files it names)."""
from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from link.bus import BusConfig

from gcs.config_schema import ConfigError, resolve_path, short


BUS_FILE_KEYS = ("tls_root_ca", "tls_certificate", "tls_private_key", "users_file", "config_file")


def extra_file_keys(out: dict) -> list[tuple[str, str]]:
    """File keys of [bus] (TLS certificates, Zenoh config file) that are set."""
    return [("bus", k) for k in BUS_FILE_KEYS if out["bus"].get(k)]


def bus_config(bus: dict, resolve: Callable[[str], Any] = lambda v: v) -> BusConfig:
    """``link.bus.BusConfig`` from the ``[bus]`` values (``resolve``: config-relative paths)."""
    tls: dict[str, Any] | None = None
    if bus.get("tls_root_ca") or bus.get("tls_certificate"):
        tls = {}
        if bus.get("tls_root_ca"):
            tls["root_ca_certificate"] = str(resolve(bus["tls_root_ca"]))
        if bus.get("tls_certificate"):
            cert, key = str(resolve(bus["tls_certificate"])), str(resolve(bus["tls_private_key"]))
            tls.update(listen_certificate=cert, listen_private_key=key)
            if bus.get("tls_mutual"):
                tls.update(connect_certificate=cert, connect_private_key=key)
        if bus.get("tls_mutual"):
            tls["enable_mtls"] = True
    users = bus.get("users_file")
    cfile = bus.get("config_file")
    # None: not set. Passed as keywords: link.bus is typed without Optional narrowing.
    unset: dict[str, Any] = dict(
        tls=tls, user=bus.get("user") or None, password=bus.get("password") or None,
        users_file=str(resolve(users)) if users else None, session_id=bus.get("session_id") or None,
        config_file=str(resolve(cfile)) if cfile else None)
    return BusConfig(mode=bus["mode"], listen=bus["listen"], connect=bus["connect"],
                     multicast_scouting=bus["multicast_scouting"], **unset)


def check_bus(bus: dict, source: str, base: Path, check_files: bool) -> None:
    """[bus] as a whole: TLS and auth keys that belong together, endpoints, and with files
    checked, PEM files that are PEM and a Zenoh config file that Zenoh accepts."""
    def fail(key: str, msg: str):
        raise ConfigError(f"{source}: bus.{key}: {msg}")

    if bool(bus.get("tls_certificate")) != bool(bus.get("tls_private_key")):
        fail("tls_private_key" if bus.get("tls_certificate") else "tls_certificate",
             "tls_certificate and tls_private_key go together; expected both or neither")
    if bus.get("tls_certificate") and not bus.get("tls_root_ca"):
        fail("tls_root_ca", "a certificate without the CA that checks the other side; expected a PEM file")
    if bus.get("tls_mutual") and not bus.get("tls_certificate"):
        fail("tls_mutual", "mutual TLS needs this session's tls_certificate and tls_private_key")
    if bool(bus.get("user")) != bool(bus.get("password")):
        fail("password" if bus.get("user") else "user", "user and password go together; expected both or neither")
    from link import ros2

    for key, allowed in (("ros2", ros2.TOPICS), ("ros2_keys", ros2.LAYOUTS)):
        bad = [v for v in bus.get(key) or [] if v not in allowed]
        if bad:
            fail(key, f"unknown {bad[0]!r}; expected some of {', '.join(repr(a) for a in allowed)}")
    if bus.get("ros2") and not bus.get("ros2_keys"):
        fail("ros2_keys", "empty while bus.ros2 asks for messages; expected 'bridge' and/or 'rmw_zenoh'")
    try:
        ros2.check_namespace(bus.get("ros2_namespace") or "")
    except ValueError as exc:
        fail("ros2_namespace", str(exc).split(": ", 1)[1])
    for key in ("ros2_frame_id", "ros2_child_frame_id"):
        if not bus.get(key):
            fail(key, "empty; expected a frame name")
        if not re.fullmatch(r"[A-Za-z0-9_./-]{1,256}", bus[key]):
            fail(key, f"got {short(bus[key])}; expected a frame name of 1-256 letters, digits, '_', '.', '/', '-'")
    if bus.get("config_file"):
        set_too = [k for k in ("listen", "connect", "tls_root_ca", "tls_certificate", "user", "users_file", "session_id")
                   if bus.get(k)] + (["mode"] if bus["mode"] != "peer" else []) \
            + (["multicast_scouting"] if bus["multicast_scouting"] else [])
        if set_too:
            fail(set_too[0], "set while bus.config_file is the whole Zenoh configuration; expected one or the other")

    def resolve(v):
        return resolve_path(v, base)

    if check_files:
        for key in ("tls_root_ca", "tls_certificate", "tls_private_key"):
            if bus.get(key):
                head = resolve(bus[key]).read_bytes()[:4096]
                if b"-----BEGIN " not in head:
                    fail(key, f"file {str(resolve(bus[key]))!r} is not PEM; expected a '-----BEGIN ...' block")
    elif bus.get("config_file"):
        return  # nothing to check without reading it
    try:
        bus_config(bus, resolve).zenoh_config()
    except ValueError as exc:
        msg = str(exc)
        key = msg.split(":", 1)[0]
        key = {"tls": "tls_root_ca", "extra": "config_file"}.get(key, key)
        fail(key, msg.split(":", 1)[1].strip() if ":" in msg else msg)


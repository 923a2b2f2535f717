"""``tagnav sitl``'s service config: the site's config with the run's ports, origin and camera
timing, written as TOML for ``tagnav run``."""
from __future__ import annotations

import json
import socket
import tomllib
from pathlib import Path


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, (str, Path)):
        return json.dumps(str(v))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _table(header: str, name: str, body: dict) -> list[str]:
    """One table (``[name]`` or ``[[name]]``) of scalars and lists, then its sub-tables."""
    out = [header]
    out += [f"{k} = {_toml_value(v)}" for k, v in body.items() if not isinstance(v, dict)]
    for k, v in body.items():
        if isinstance(v, dict):
            out.append(f"[{name}.{k}]")
            out += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return out


def dump_toml(data: dict) -> str:
    """A service config as TOML: tables of scalars and lists, and arrays of tables."""
    out = []
    for section, body in data.items():
        if isinstance(body, list) and body and all(isinstance(e, dict) for e in body):
            for e in body:
                out += _table(f"[[{section}]]", section, e)
            continue
        out += _table(f"[{section}]", section, body)
        out.append("")
    return "\n".join(out) + "\n"


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def service_config(site: Path, ports: dict, origin: tuple | None, latency_ms: float, overrides: dict,
                   mavlink_url: str | None = None) -> dict:
    """The site's config with this run's ports, origin and camera timing (paths made absolute).
    ``mavlink_url``: where TagNav's MAVLink goes (default: ``udpin`` on ``ports['tagnav']``, where
    ArduPilot's SITL sends)."""
    data = tomllib.loads(site.read_text())
    base = site.parent
    for sec, key in (("camera", "calibration"), ("map", "file")):
        if key in data.get(sec, {}):
            data[sec][key] = str((base / data[sec][key]).resolve())
    data.setdefault("service", {})
    mav = data.setdefault("mavlink", {})
    mav["url"] = mavlink_url or f"udpin:127.0.0.1:{ports['tagnav']}"
    if origin is None:   # none sent (PX4 with vision height: docs/setup-px4.md section 4)
        for k in ("origin_lat_deg", "origin_lon_deg", "origin_alt_m"):
            mav.pop(k, None)
    else:
        mav.update(origin_lat_deg=origin[0], origin_lon_deg=origin[1], origin_alt_m=origin[2])
    data.setdefault("video", {}).update(source=f"udp://127.0.0.1:{ports['video']}", timestamps="mapped",
                                        latency_ms=float(latency_ms))
    data["bus"] = dict(data.get("bus", {}), enabled=True, mode="peer", listen=[f"tcp/127.0.0.1:{ports['bus']}"])
    for dotted, value in overrides.items():
        sec, key = dotted.split(".", 1)
        data.setdefault(sec, {})[key] = value
    return data


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

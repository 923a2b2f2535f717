"""The Zenoh bus: one session per service, key space ``tagnav/v1/<vehicle_id>/<topic>``.

Topics (schemas in ``docs/bus.md``): ``pose``, ``status``, ``detections``, ``telemetry``,
``truth``, ``audit`` (JSON, encoding ``application/json``, each with ``"schema":
"tagnav/<topic>/1"`` and ``"stamp"`` = UNIX time of publication in seconds), ``video``
(``link.video.pack_image`` bytes). Queryables under the same prefix (``status``, ``map``).
Liveliness tokens: ``tagnav/v1/<vehicle_id>/alive/<name>``.

``BusConfig`` becomes Zenoh's own JSON5 config (mode, listen/connect endpoints, no listener
unless one is given, multicast scouting off by default, gossip, TLS, user/password auth, a
fixed session id; ``extra`` is deep-merged last) or is a Zenoh config file, so everything
Zenoh can do stays reachable without new code here.
"""
from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

KEY_ROOT = "tagnav/v1"
SCHEMA_VERSION = 1
JSON = "application/json"
MODES = ("peer", "client", "router")


class BusError(RuntimeError):
    """A bus operation failed (session open, bad key, payload that cannot be encoded)."""


@dataclass
class BusConfig:
    """What ``Bus`` needs to open a Zenoh session (see ``to_zenoh_json``).

    ``listen`` empty means no listener at all (Zenoh's own default would listen on every
    interface on a random port). ``tls`` (``transport.link.tls``: ``root_ca_certificate``,
    ``listen_certificate``, ``listen_private_key``, ``connect_certificate``,
    ``connect_private_key``, ``enable_mtls``) requires every endpoint to be ``tls/``.
    ``user``/``password`` authenticate this session to the ones it connects to, ``users_file``
    (``user:password`` lines, Zenoh's ``dictionary_file``) lists who may connect to it.
    ``session_id`` fixes the Zenoh id (hex) so that consumers can pin it. ``config_file`` is a
    Zenoh JSON5 file that is the whole session configuration (the other fields must then be
    left at their defaults)."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool | None = None  # None: Zenoh's default
    tls: dict | None = None
    user: str | None = None
    password: str | None = None
    users_file: str | None = None
    session_id: str | None = None
    config_file: str | None = None
    extra: dict = field(default_factory=dict)  # deep-merged into the Zenoh config last

    def to_zenoh_json(self) -> dict:
        """The Zenoh JSON5 config as a dict (checked: mode, endpoints, TLS, auth, id); errors
        are ValueErrors that start with the field's name."""
        if self.config_file:
            raise ValueError(f"config_file: the session configuration is the file {self.config_file!r}; "
                             "use zenoh_config()")
        if self.mode not in MODES:
            raise ValueError(f"mode: got {self.mode!r}; expected one of {', '.join(MODES)}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if isinstance(eps, str) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"{name}: got {eps!r}; expected a list of endpoints like 'tcp/127.0.0.1:7447'")
            if self.tls:
                plain = [e for e in eps if not e.startswith(("tls/", "quic/"))]
                if plain:
                    raise ValueError(f"{name}: {plain[0]!r} is not encrypted while TLS is configured; "
                                     "expected tls/HOST:PORT endpoints only")
        cfg: dict[str, Any] = {"mode": self.mode, "scouting": {"multicast": {"enabled": bool(self.multicast_scouting)}},
                               # explicit, even when empty: Zenoh's default is every interface
                               "listen": {"endpoints": list(self.listen)}}
        if self.connect:
            cfg["connect"] = {"endpoints": list(self.connect)}
        if self.gossip is not None:
            cfg["scouting"]["gossip"] = {"enabled": bool(self.gossip)}
        if self.tls:
            cfg.setdefault("transport", {}).setdefault("link", {})["tls"] = dict(self.tls)
        if self.user is not None or self.password is not None:
            if not (self.user and self.password):
                raise ValueError("user: user and password must be given together")
        if self.user or self.users_file:
            usrpwd: dict[str, Any] = {}
            if self.user:
                usrpwd.update(user=self.user, password=self.password)
            if self.users_file:
                usrpwd["dictionary_file"] = str(self.users_file)
            cfg.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}
        if self.session_id is not None:
            sid = str(self.session_id).lower()
            if not (1 <= len(sid) <= 32 and all(c in "0123456789abcdef" for c in sid) and sid[0] != "0"):
                raise ValueError(f"session_id: got {self.session_id!r}; expected 1-32 hex digits, not starting with 0")
            cfg["id"] = sid
        return _deep_merge(cfg, self.extra)

    def zenoh_config(self):
        """A ``zenoh.Config`` (from ``config_file`` or from ``to_zenoh_json``)."""
        import zenoh

        if self.config_file:
            changed = [f for f in self.__dataclass_fields__ if f != "config_file"
                       and getattr(self, f) != getattr(_DEFAULT, f)]
            if changed:
                raise ValueError(f"{changed[0]}: set while config_file {self.config_file!r} is the whole Zenoh "
                                 "configuration; expected one or the other")
            try:
                return zenoh.Config.from_file(str(self.config_file))
            except Exception as exc:  # zenoh.ZError: unreadable file, bad JSON5, unknown key
                raise ValueError(f"config_file: {self.config_file!r}: {exc}") from None
        try:
            return zenoh.Config.from_json5(json.dumps(self.to_zenoh_json()))
        except zenoh.ZError as exc:
            raise ValueError(f"extra: Zenoh refuses the configuration: {exc}") from None

    @classmethod
    def from_dict(cls, d: dict, where: str = "bus") -> "BusConfig":
        """From a config table (e.g. ``[bus]`` of the service TOML); unknown keys are errors."""
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; expected {sorted(known)}")
        cfg = cls(**d)
        cfg.zenoh_config()  # validate now, with the location
        return cfg


_DEFAULT = BusConfig()


def loopback_config(mode: str = "peer", listen_port: int | None = None, connect_ports: Sequence[int] = (),
                    gossip: bool = False) -> BusConfig:
    """A config that stays on 127.0.0.1 (tests, demo): explicit endpoints, no scouting."""
    return BusConfig(mode=mode, listen=[f"tcp/127.0.0.1:{listen_port}"] if listen_port else [],
                     connect=[f"tcp/127.0.0.1:{p}" for p in connect_ports], multicast_scouting=False, gossip=gossip)


def _deep_merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in (extra or {}).items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def encode_json(topic: str, payload: dict) -> bytes:
    """Payload dict -> JSON bytes with ``schema`` and ``stamp`` added (docs/bus.md)."""
    if not isinstance(payload, dict):
        raise BusError(f"bus topic {topic!r}: payload must be a dict, got {type(payload).__name__}")
    body = {"schema": f"tagnav/{topic.split('/')[0]}/{SCHEMA_VERSION}", "stamp": time.time(), **payload}
    try:
        return json.dumps(body, default=_json_default, allow_nan=False, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise BusError(f"bus topic {topic!r}: payload not JSON-encodable ({exc}); NaN/inf are not allowed") from exc


def _check_chunks(key: str) -> None:
    for chunk in key.split("/"):
        if not chunk or chunk.startswith("@"):
            raise BusError(f"bus key {key!r}: empty chunk or chunk starting with '@' (see docs/bus.md)")


class Bus:
    """A Zenoh session bound to one vehicle's key space. Thread-safe; close() within timeout."""

    def __init__(self, config: BusConfig, vehicle_id: str):
        import zenoh

        self._zenoh = zenoh
        if not vehicle_id or any(c in vehicle_id for c in "/*$?#@ "):
            raise ValueError(f"bus vehicle_id {vehicle_id!r}: must be one key chunk (no / * $ ? # @ or spaces)")
        self.config = config
        self.vehicle_id = vehicle_id
        zcfg = config.zenoh_config()
        try:
            self.session = zenoh.open(zcfg)
        except Exception as exc:  # zenoh.ZError: bad endpoint, port in use, TLS files...
            where = (f"config file {config.config_file}" if config.config_file else
                     f"mode {config.mode}, listen {config.listen}, connect {config.connect}")
            raise BusError(f"cannot open Zenoh session ({where}): {exc}") from exc
        self.zid = str(self.session.zid())
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, ...], Any] = {}  # (topic, encoding) or ("key", key, encoding)
        self._handles: list[Any] = []
        self.counters = {"published": 0, "received": 0, "bad_payloads": 0, "callback_errors": 0,
                         "queries_served": 0, "query_errors": 0, "foreign_replies": 0, "impostor_replies": 0}
        self.impostors: list[str] = []
        self._guard_wake = threading.Event()
        self.last_error: str | None = None
        self._closed = False

    # -- keys -----------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        """``tagnav/v1/<vehicle_id>/<topic>``."""
        _check_chunks(topic)
        return f"{KEY_ROOT}/{self.vehicle_id}/{topic}"

    def key_expr(self, topic_or_key_expr: str) -> str:
        """A topic of this vehicle, or an absolute key expression (starts with tagnav/ or has a wildcard)."""
        if topic_or_key_expr.startswith(KEY_ROOT.split("/")[0] + "/") or "*" in topic_or_key_expr:
            _check_chunks(topic_or_key_expr)
            return topic_or_key_expr
        return self.key(topic_or_key_expr)

    # -- publish --------------------------------------------------------------------------
    def _publisher(self, topic: str, encoding: str):
        with self._lock:
            pub = self._publishers.get((topic, encoding))
            if pub is None:
                pub = self.session.declare_publisher(self.key(topic), encoding=encoding)
                self._publishers[(topic, encoding)] = pub
            return pub

    def publish(self, topic: str, payload: dict) -> None:
        """JSON sample on ``key(topic)``, ``schema`` and ``stamp`` added (docs/bus.md)."""
        data = encode_json(topic, payload)
        self._publisher(topic, JSON).put(data)
        self.counters["published"] += 1

    def publish_bytes(self, topic: str, data: bytes, encoding: str = "application/octet-stream") -> None:
        """Raw sample (images: ``link.video.pack_image``)."""
        self._publisher(topic, encoding).put(bytes(data))
        self.counters["published"] += 1

    def publish_key(self, key_expr: str, data: bytes, encoding: str, attachment: bytes | None = None) -> None:
        """Raw sample on an absolute key outside ``tagnav/v1`` (the ROS 2 keys of
        ``link.ros2``), with an optional Zenoh attachment."""
        with self._lock:
            pub = self._publishers.get(("key", key_expr, encoding))
            if pub is None:
                _check_chunks(key_expr)
                pub = self.session.declare_publisher(key_expr, encoding=encoding)
                self._publishers[("key", key_expr, encoding)] = pub
        pub.put(bytes(data), attachment=None if attachment is None else bytes(attachment))
        self.counters["published"] += 1

    # -- subscribe ------------------------------------------------------------------------
    def _decode(self, key: str, sample_payload, encoding: str):
        data = sample_payload.to_bytes()
        if encoding.split(";")[0] == JSON:
            try:
                obj = json.loads(data)
            except ValueError as exc:
                raise ValueError(f"{key}: invalid JSON ({exc})") from exc
            if not isinstance(obj, dict):
                raise ValueError(f"{key}: JSON payload is not an object")
            return obj
        return data

    def subscribe(self, topic_or_key_expr: str, callback: Callable[[str, dict | bytes], None]):
        """Call ``callback(key, payload)`` for each sample: dict for JSON, bytes otherwise.
        Bad payloads and callback exceptions are counted, not raised (Zenoh's thread)."""
        zenoh = self._zenoh

        def on_sample(sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            self.counters["received"] += 1
            try:
                payload = self._decode(key, sample.payload, str(sample.encoding))
            except ValueError as exc:
                self.counters["bad_payloads"] += 1
                self.last_error = str(exc)
                return
            try:
                callback(key, payload)
            except Exception as exc:
                self.counters["callback_errors"] += 1
                self.last_error = f"{key}: callback {exc!r}"

        sub = self.session.declare_subscriber(self.key_expr(topic_or_key_expr), on_sample)
        self._handles.append(sub)
        return sub

    # -- queries --------------------------------------------------------------------------
    def serve(self, topic: str, handler: Callable[[], dict]):
        """Queryable on ``key(topic)`` answering ``handler()`` as JSON (schema/stamp added)."""
        key = self.key(topic)

        def on_query(query) -> None:
            try:
                data = encode_json(topic, handler())
            except Exception as exc:
                self.counters["query_errors"] += 1
                self.last_error = f"{key}: query handler {exc!r}"
                query.reply_err(json.dumps({"error": str(exc), "key": key}).encode(), encoding=JSON)
                return
            query.reply(key, data, encoding=JSON)
            self.counters["queries_served"] += 1

        q = self.session.declare_queryable(key, on_query)
        self._handles.append(q)
        return q

    def query(self, key_expr: str, timeout: float = 2.0, replier: str | None = None) -> list[tuple[str, dict | bytes]]:
        """Replies from the matching queryables within ``timeout`` s (error replies raise BusError).

        Any session on the bus can declare a queryable on any key, and Zenoh's default target
        answers from one of them. With ``replier`` (a Zenoh id, e.g. the ``bus.zid`` a
        vehicle's status carries or its pinned ``session_id``) every queryable is asked and
        only that session's replies count; the others are counted as ``foreign_replies``."""
        zenoh = self._zenoh
        ke = self.key_expr(key_expr)
        out: list[tuple[str, dict | bytes]] = []
        errors: list[str] = []
        kw = {}
        if replier is not None:
            replier = str(replier).lower()
            kw = dict(target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
        for reply in self.session.get(ke, timeout=float(timeout), **kw):
            rid = reply.replier_id
            zid = str(rid.zid) if rid is not None else None
            if replier is not None and zid != replier:
                self.counters["foreign_replies"] += 1
                errors.append(f"reply from session {zid} ignored (expected {replier})")
                continue
            if reply.ok is not None:
                s = reply.ok
                key = str(s.key_expr)
                try:
                    out.append((key, self._decode(key, s.payload, str(s.encoding))))
                except ValueError as exc:
                    self.counters["bad_payloads"] += 1
                    errors.append(str(exc))
            else:
                errors.append(reply.err.payload.to_bytes().decode(errors="replace"))
        if errors and not out:
            raise BusError(f"query {ke!r}: {'; '.join(errors)}")
        return out

    def guard(self, topics=("status", "map"), every_s: float = 5.0, on_impostor: Callable[[str], None] | None = None):
        """Watch for other sessions answering on this vehicle's queryables: every ``every_s``
        ask each ``key(topic)`` of all queryables and note any replier that is not this
        session (an impostor, or a second service with the same vehicle_id). Each such
        session is reported once through ``on_impostor(message)`` and listed in ``info()``."""
        zenoh = self._zenoh
        keys = [self.key(t) for t in topics]

        def run() -> None:
            while not self._closed:
                for key in keys:
                    try:
                        replies = list(self.session.get(key, timeout=1.0, target=zenoh.QueryTarget.ALL,
                                                        consolidation=zenoh.ConsolidationMode.NONE))
                    except Exception:  # the session is closing
                        return
                    for reply in replies:
                        zid = str(reply.replier_id.zid) if reply.replier_id is not None else "?"
                        if zid == self.zid:
                            continue
                        self.counters["impostor_replies"] += 1
                        if zid not in self.impostors:
                            self.impostors.append(zid)
                            msg = (f"bus: session {zid} also answers {key} (another process claims vehicle "
                                   f"{self.vehicle_id!r}; consumers that check the replier ignore it, docs/bus.md)")
                            self.last_error = msg
                            if on_impostor is not None:
                                on_impostor(msg)
                self._guard_wake.wait(every_s)

        t = threading.Thread(target=run, name="bus-guard", daemon=True)
        t.start()
        return t

    def info(self) -> dict:
        """For the status: this session's Zenoh id, the counters and the impostors seen."""
        return dict(zid=self.zid, impostors=list(self.impostors), **self.counters)

    # -- liveliness -----------------------------------------------------------------------
    def liveliness_token(self, name: str = "service"):
        """Declare ``tagnav/v1/<vehicle_id>/alive/<name>``; it vanishes when the session ends."""
        tok = self.session.liveliness().declare_token(self.key(f"alive/{name}"))
        self._handles.append(tok)
        return tok

    def declare_token(self, key_expr: str):
        """A liveliness token on an absolute key (e.g. rmw_zenoh's ``@ros2_lv/...`` graph)."""
        tok = self.session.liveliness().declare_token(key_expr)
        self._handles.append(tok)
        return tok

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]):
        """``callback(key, alive)`` for tokens matching key_expr (those alive now included)."""
        zenoh = self._zenoh

        def on_sample(sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                self.counters["callback_errors"] += 1
                self.last_error = f"liveliness callback {exc!r}"

        sub = self.session.liveliness().declare_subscriber(self.key_expr(key_expr), on_sample, history=True)
        self._handles.append(sub)
        return sub

    # -- lifetime -------------------------------------------------------------------------
    def close(self, timeout: float = 2.0) -> None:
        """Undeclare everything and close the session; gives up waiting after ``timeout`` s."""
        if self._closed:
            return
        self._closed = True
        self._guard_wake.set()

        def _close() -> None:
            for h in list(self._publishers.values()) + self._handles:
                try:
                    h.undeclare()
                except Exception:
                    pass
            self.session.close()

        t = threading.Thread(target=_close, name="bus-close", daemon=True)
        t.start()
        t.join(timeout)
        if t.is_alive():
            self.last_error = f"session close did not finish within {timeout} s"

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def router_session(listen: list[str], extra: dict | None = None, config: BusConfig | None = None):
    """A bare Zenoh router session (``tagnav router``): the meeting point of a fleet.
    ``config``: TLS, users file, ... (its mode and listen endpoints are set here)."""
    import dataclasses

    import zenoh

    cfg = dataclasses.replace(config or BusConfig(), mode="router", listen=list(listen), extra=extra or {})
    zcfg = cfg.zenoh_config()
    try:
        return zenoh.open(zcfg)
    except Exception as exc:
        raise BusError(f"cannot open Zenoh router on {listen}: {exc}") from exc


def finite(x: float) -> float | None:
    """NaN/inf -> None (JSON has no NaN): for optional numeric fields."""
    return None if x is None or not math.isfinite(x) else float(x)

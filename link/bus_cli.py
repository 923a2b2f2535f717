"""``tagnav echo [--vehicle ID] [TOPIC | KEY_EXPR]``: print what is on the Zenoh bus, one line a sample.

JSON samples print as ``<key> <json>``, others as ``<key> <N bytes, encoding>``; with
``--alive`` liveliness tokens print as ``<key> ALIVE`` / ``<key> GONE``. ``--query status
--zid ZID`` asks a queryable once and prints only the replies of session ZID.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import threading
import time

# Zenoh locators: <protocol>/<address>[?metadata][#config] (zenoh-protocol's EndPoint); the IP
# transports take HOST:PORT with HOST a name, an IPv4 address or a bracketed IPv6 address.
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})$")
# Zenoh's errors end with the Rust source location ("... at /root/.cargo/.../orchestrator.rs:447.")
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


def endpoint(text: str) -> str:
    """argparse type: a Zenoh endpoint such as ``tcp/127.0.0.1:7447`` (refused with the form expected)."""
    proto, sep, address = text.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in _IP_PROTOCOLS + _OTHER_PROTOCOLS or not address:
        raise argparse.ArgumentTypeError(f"{text!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447 "
                                         f"(protocols {', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)})")
    if proto in _IP_PROTOCOLS:
        m = _HOST_PORT.match(address)
        if not m or int(m.group(2)) > 65535:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {proto}/HOST:PORT with PORT 0-65535, "
                                             f"e.g. {proto}/127.0.0.1:7447")
    return text


def zenoh_message(exc: BaseException) -> str:
    """A Zenoh error without the Rust source paths it carries."""
    return _RUST_LOCATION.sub("", str(exc)).strip()


def add_session_arguments(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """Endpoint options shared by the bus commands."""
    parser.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                        help=f"Zenoh mode (default: client if --connect is given, else {default_mode})")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                        help="endpoint to listen on (repeatable)")
    parser.add_argument("--multicast", action="store_true",
                        help="enable multicast scouting (off by default: nothing leaves the given endpoints)")
    parser.add_argument("--tls-root-ca", default=None, metavar="PEM",
                        help="CA that signed the other side's certificate (turns TLS on: tls/ endpoints only)")
    parser.add_argument("--tls-certificate", default=None, metavar="PEM", help="this session's certificate (mutual TLS)")
    parser.add_argument("--tls-private-key", default=None, metavar="PEM", help="its private key")
    parser.add_argument("--user", default=None, help="user name for Zenoh user/password authentication")
    parser.add_argument("--password", default=None, help="password for --user")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="a Zenoh JSON5 config file as the whole session configuration")


def session_config(args: argparse.Namespace, default_mode: str = "peer"):
    """The BusConfig the session options describe."""
    from link.bus import BusConfig

    if args.zenoh_config:
        return BusConfig(config_file=args.zenoh_config)
    tls = None
    if args.tls_root_ca:
        tls = {"root_ca_certificate": args.tls_root_ca}
        if args.tls_certificate:
            tls.update(connect_certificate=args.tls_certificate, connect_private_key=args.tls_private_key,
                       listen_certificate=args.tls_certificate, listen_private_key=args.tls_private_key)
    mode = args.mode or ("client" if args.connect else default_mode)
    return BusConfig(mode=mode, listen=args.listen, connect=args.connect, multicast_scouting=args.multicast,
                     tls=tls, user=args.user, password=args.password)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("topic", nargs="?", default="**",
                        help="topic or key expression under tagnav/v1/<vehicle>/ (default: everything), or a "
                             "whole key expression such as 'tagnav/v1/*/pose' (every vehicle's pose)")
    parser.add_argument("--vehicle", default="*", help="vehicle id (default: all vehicles)")
    parser.add_argument("--count", type=int, default=0, help="exit after this many samples (0: never)")
    parser.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    parser.add_argument("--alive", action="store_true", help="also print liveliness tokens (services up/down)")
    parser.add_argument("--query", default=None, metavar="NAME",
                        help="ask the queryable NAME (status, map) of --vehicle once, print the replies and exit")
    parser.add_argument("--zid", default=None,
                        help="with --query: accept replies only from this Zenoh session id (the vehicle's bus.zid)")
    parser.add_argument("--wait", type=float, default=10.0, metavar="S",
                        help="give up (exit 3) if no other Zenoh session is reachable and nothing arrived within "
                             "S seconds (default 10; 0: wait for ever)")
    add_session_arguments(parser)


def format_sample(key: str, payload) -> str:
    if isinstance(payload, dict):
        return f"{key} {json.dumps(payload, separators=(',', ':'))}"
    return f"{key} <{len(payload)} bytes>"


def run(args: argparse.Namespace) -> int:
    from link.bus import KEY_ROOT, Bus, BusError

    # a whole key expression (``tagnav/v1/*/pose``: every vehicle's pose) or a topic of --vehicle
    key_expr = args.topic if args.topic.startswith(f"{KEY_ROOT}/") else f"{KEY_ROOT}/{args.vehicle}/{args.topic}"
    try:
        cfg = session_config(args)
    except ValueError as exc:
        return error(str(exc), EXIT_USAGE)
    try:
        bus = Bus(cfg, "echo")
    except ValueError as exc:
        return error(zenoh_message(exc), EXIT_USAGE)
    except BusError as exc:             # nothing listens at --connect, a port in use, a TLS file
        hint = " (is the service running? --connect takes its bus.listen endpoint)" if args.connect else ""
        return error(f"{zenoh_message(exc)}{hint}", EXIT_START)
    if args.query:
        return _query(bus, f"{KEY_ROOT}/{args.vehicle}/{args.query}", args)
    done = threading.Event()
    lock = threading.Lock()
    seen = [0]

    def emit(line: str) -> None:
        with lock:
            if done.is_set():           # --count reached: samples arriving before close are not printed
                return
            print(line, flush=True)
            seen[0] += 1
            if args.count and seen[0] >= args.count:
                done.set()

    try:
        bus.subscribe(key_expr, lambda k, p: emit(format_sample(k, p)))
        if args.alive:
            bus.watch_liveliness(f"{KEY_ROOT}/{args.vehicle}/alive/**",
                                 lambda k, alive: emit(f"{k} {'ALIVE' if alive else 'GONE'}"))
        print(f"# listening on {key_expr}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        deadline = t0 + args.duration if args.duration > 0 else None
        while not done.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if args.wait > 0 and now - t0 >= args.wait and not seen[0] and not _has_peer(bus):
                where = ", ".join(args.connect + args.listen) or (
                    "multicast scouting" if args.multicast else "no --connect or --listen endpoint given")
                return error(f"no Zenoh session reachable within {args.wait:g} s ({where}); give the service's "
                              "bus.listen endpoint with --connect, e.g. --connect tcp/127.0.0.1:7447", EXIT_START)
            done.wait(0.1)
    except KeyboardInterrupt:
        pass
    except (BusError, ValueError) as exc:
        return error(zenoh_message(exc), EXIT_FAILURE)
    finally:
        bus.close()
    return 0


EXIT_FAILURE, EXIT_USAGE, EXIT_START = 1, 2, 3   # gcs/cli.py's codes (link/ does not import gcs/)


def error(message: str, code: int) -> int:
    """The one error line of every tagnav command (gcs.cli.error)."""
    print(f"tagnav: error: {message}", file=sys.stderr, flush=True)
    return code


def _has_peer(bus) -> bool:
    """Another Zenoh session (router or peer) is connected to this one."""
    try:
        info = bus.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))
    except Exception:  # a closed session: nothing reachable
        return False


def _query(bus, key_expr: str, args: argparse.Namespace) -> int:
    """One query; with --zid only that session's replies are printed (docs/bus.md)."""
    from link.bus import BusError

    timeout = args.duration if args.duration > 0 else 2.0
    try:
        # the route to a just-connected session takes a moment: ask until a reply or the deadline
        deadline = time.monotonic() + timeout
        replies: list[tuple[str, dict | bytes]] = []
        while not replies and time.monotonic() < deadline:
            replies = bus.query(key_expr, timeout=min(1.0, max(0.1, deadline - time.monotonic())), replier=args.zid)
        for key, payload in replies:
            print(format_sample(key, payload), flush=True)
    except (BusError, ValueError) as exc:
        return error(zenoh_message(exc), EXIT_FAILURE)
    finally:
        foreign = bus.counters["foreign_replies"]
        bus.close()
    if foreign:
        print(f"# {foreign} replies from other sessions than {args.zid} ignored", file=sys.stderr)
    if not replies:
        return error(f"no reply to {key_expr} within {timeout:g} s", EXIT_FAILURE)
    return 0

"""``tagnav echo [--vehicle ID] [TOPIC]``: print what is on the Zenoh bus, one line a sample.

JSON samples print as ``<key> <json>``, others as ``<key> <N bytes, encoding>``; with
``--alive`` liveliness tokens print as ``<key> ALIVE`` / ``<key> GONE``. ``--query status
--zid ZID`` asks a queryable once and prints only the replies of session ZID.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time


def add_session_arguments(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """Endpoint options shared by the bus commands."""
    parser.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                        help=f"Zenoh mode (default: client if --connect is given, else {default_mode})")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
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
                        help="topic or key expression under tagnav/v1/<vehicle>/ (default: everything)")
    parser.add_argument("--vehicle", default="*", help="vehicle id (default: all vehicles)")
    parser.add_argument("--count", type=int, default=0, help="exit after this many samples (0: never)")
    parser.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    parser.add_argument("--alive", action="store_true", help="also print liveliness tokens (services up/down)")
    parser.add_argument("--query", default=None, metavar="NAME",
                        help="ask the queryable NAME (status, map) of --vehicle once, print the replies and exit")
    parser.add_argument("--zid", default=None,
                        help="with --query: accept replies only from this Zenoh session id (the vehicle's bus.zid)")
    add_session_arguments(parser)


def format_sample(key: str, payload) -> str:
    if isinstance(payload, dict):
        return f"{key} {json.dumps(payload, separators=(',', ':'))}"
    return f"{key} <{len(payload)} bytes>"


def run(args: argparse.Namespace) -> int:
    from link.bus import KEY_ROOT, Bus, BusError

    key_expr = f"{KEY_ROOT}/{args.vehicle}/{args.topic}"
    try:
        bus = Bus(session_config(args), "echo")
    except (BusError, ValueError) as exc:
        print(f"tagnav echo: {exc}", file=sys.stderr)
        return 1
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
        deadline = time.monotonic() + args.duration if args.duration > 0 else None
        while not done.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            done.wait(0.1)
    except KeyboardInterrupt:
        pass
    except (BusError, ValueError) as exc:
        print(f"tagnav echo: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.close()
    return 0


def _query(bus, key_expr: str, args: argparse.Namespace) -> int:
    """One query; with --zid only that session's replies are printed (docs/bus.md)."""
    from link.bus import BusError

    timeout = args.duration if args.duration > 0 else 2.0
    try:
        # the route to a just-connected session takes a moment: ask until a reply or the deadline
        deadline = time.monotonic() + timeout
        replies = []
        while not replies and time.monotonic() < deadline:
            replies = bus.query(key_expr, timeout=min(1.0, max(0.1, deadline - time.monotonic())), replier=args.zid)
        for key, payload in replies:
            print(format_sample(key, payload), flush=True)
    except (BusError, ValueError) as exc:
        print(f"tagnav echo: {exc}", file=sys.stderr)
        return 1
    finally:
        foreign = bus.counters["foreign_replies"]
        bus.close()
    if foreign:
        print(f"# {foreign} replies from other sessions than {args.zid} ignored", file=sys.stderr)
    if not replies:
        print(f"tagnav echo: no reply to {key_expr} within {timeout:g} s", file=sys.stderr)
        return 1
    return 0

"""``tagnav echo [--vehicle ID] [TOPIC]``: print what is on the Zenoh bus, one line a sample.

JSON samples print as ``<key> <json>``, others as ``<key> <N bytes, encoding>``; with
``--alive`` liveliness tokens print as ``<key> ALIVE`` / ``<key> GONE``.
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


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("topic", nargs="?", default="**",
                        help="topic or key expression under tagnav/v1/<vehicle>/ (default: everything)")
    parser.add_argument("--vehicle", default="*", help="vehicle id (default: all vehicles)")
    parser.add_argument("--count", type=int, default=0, help="exit after this many samples (0: never)")
    parser.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    parser.add_argument("--alive", action="store_true", help="also print liveliness tokens (services up/down)")
    add_session_arguments(parser)


def format_sample(key: str, payload) -> str:
    if isinstance(payload, dict):
        return f"{key} {json.dumps(payload, separators=(',', ':'))}"
    return f"{key} <{len(payload)} bytes>"


def run(args: argparse.Namespace) -> int:
    from link.bus import KEY_ROOT, Bus, BusConfig, BusError

    mode = args.mode or ("client" if args.connect else "peer")
    cfg = BusConfig(mode=mode, listen=args.listen, connect=args.connect, multicast_scouting=args.multicast)
    key_expr = f"{KEY_ROOT}/{args.vehicle}/{args.topic}"
    try:
        bus = Bus(cfg, "echo")
    except (BusError, ValueError) as exc:
        print(f"tagnav echo: {exc}", file=sys.stderr)
        return 1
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

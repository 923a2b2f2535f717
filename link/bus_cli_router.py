"""``tagnav router``: open a Zenoh router session for a fleet (services, vehicles, echo) to meet at.

Listens on ``tcp/127.0.0.1:7447`` by default; give ``--listen tcp/0.0.0.0:7447`` to accept
clients over the network. Prints the router's id, then each session that comes or goes.
"""
from __future__ import annotations

import argparse
import sys
import time


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="another router to connect to (repeatable)")
    parser.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")


def run(args: argparse.Namespace) -> int:
    from link.bus import BusError, router_session

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    extra = {"connect": {"endpoints": args.connect}} if args.connect else {}
    try:
        session = router_session(listen, extra=extra)
    except (BusError, ValueError) as exc:
        print(f"tagnav router: {exc}", file=sys.stderr)
        return 1
    print(f"router {session.zid()} listening on {', '.join(listen)}", flush=True)
    known: set[str] = set()
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while deadline is None or time.monotonic() < deadline:
            now = {f"{t.whatami} {t.zid}" for t in session.info.transports()}
            for s in sorted(now - known):
                print(f"+ {s}", flush=True)
            for s in sorted(known - now):
                print(f"- {s}", flush=True)
            known = now
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0

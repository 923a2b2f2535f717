"""``tagnav router``: open a Zenoh router session for a fleet (services, vehicles, echo) to meet at.

Listens on ``tcp/127.0.0.1:7447`` by default; give ``--listen tcp/0.0.0.0:7447`` to accept
clients over the network, and secure it (``--tls-*`` with ``tls/`` endpoints, ``--users-file``;
docs/bus.md). Prints the router's id, then each session that comes or goes.
"""
from __future__ import annotations

import argparse
import time


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="another router to connect to (repeatable)")
    parser.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    parser.add_argument("--tls-root-ca", default=None, metavar="PEM",
                        help="CA of the sessions' certificates (turns TLS on: tls/ endpoints only)")
    parser.add_argument("--tls-certificate", default=None, metavar="PEM", help="the router's certificate")
    parser.add_argument("--tls-private-key", default=None, metavar="PEM", help="its private key")
    parser.add_argument("--tls-mutual", action="store_true", help="admit only sessions with a certificate of that CA")
    parser.add_argument("--users-file", default=None, metavar="FILE",
                        help="user:password lines: only these may connect (Zenoh usrpwd dictionary)")
    parser.add_argument("--config", default=None, metavar="JSON5",
                        help="a Zenoh router config file as the whole configuration (configs/zenoh-router.json5); "
                             "the other session options must then be left out")


def run(args: argparse.Namespace) -> int:
    from link.bus import BusConfig, BusError, router_session

    if args.config:
        return _serve_config_file(args)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    extra = {"connect": {"endpoints": args.connect}} if args.connect else {}
    tls = None
    if args.tls_root_ca or args.tls_certificate:
        tls = {k: v for k, v in (("root_ca_certificate", args.tls_root_ca), ("listen_certificate", args.tls_certificate),
                                 ("listen_private_key", args.tls_private_key)) if v}
        if args.tls_mutual:
            tls["enable_mtls"] = True
    try:
        session = router_session(listen, extra=extra, config=BusConfig(tls=tls, users_file=args.users_file))
    except (BusError, ValueError) as exc:
        from link.bus_cli import EXIT_START, EXIT_USAGE, error, zenoh_message

        return error(zenoh_message(exc), EXIT_USAGE if isinstance(exc, ValueError) else EXIT_START)
    print(f"router {session.zid()} listening on {', '.join(listen)}", flush=True)
    return _watch(session, args)


def _serve_config_file(args: argparse.Namespace) -> int:
    """``--config``: the file is the router's whole Zenoh configuration (its mode must be router)."""
    import json

    import zenoh

    from link.bus import BusConfig, BusError
    from link.bus_cli import EXIT_START, EXIT_USAGE, error, zenoh_message

    others = [f"--{n.replace('_', '-')}" for n in ("listen", "connect", "tls_root_ca", "tls_certificate",
                                                  "tls_private_key", "users_file") if getattr(args, n)]
    if others or args.tls_mutual:
        return error(f"--config {args.config}: the file is the whole configuration; leave out "
                     f"{', '.join(others or ['--tls-mutual'])}", EXIT_USAGE)
    try:
        zcfg = BusConfig(config_file=args.config).zenoh_config()
        mode = json.loads(zcfg.get_json("mode"))
    except (ValueError, zenoh.ZError) as exc:
        return error(zenoh_message(exc), EXIT_USAGE)
    if mode != "router":
        return error(f"--config {args.config}: mode is {mode!r}; expected \"router\"", EXIT_USAGE)
    try:
        session = zenoh.open(zcfg)
    except Exception as exc:
        return error(zenoh_message(BusError(f"cannot open Zenoh router from {args.config}: {exc}")), EXIT_START)
    listen = json.loads(zcfg.get_json("listen/endpoints"))
    print(f"router {session.zid()} listening on {', '.join(map(str, listen))} ({args.config})", flush=True)
    return _watch(session, args)


def _watch(session, args: argparse.Namespace) -> int:
    """Print each session that comes or goes until --duration passes (or Ctrl-C)."""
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

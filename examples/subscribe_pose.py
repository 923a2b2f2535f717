"""Print the pose TagNav publishes on Zenoh, one line per estimate.

Needs only the Zenoh Python package (``pip install eclipse-zenoh``), not TagNav itself:

    python examples/subscribe_pose.py --connect tcp/127.0.0.1:7447 --vehicle drone1

``--connect`` is an endpoint the service (its ``bus.listen``) or a Zenoh router listens on;
for a secured bus (TLS, user and password: docs/bus.md) pass a whole Zenoh JSON5 config with
``--zenoh-config FILE`` instead.
The payload is the ``pose`` topic of docs/bus.md: ``tagnav/v1/<vehicle_id>/pose``, JSON.
Each line: vehicle time (s), state, NED position (m), yaw (deg), the largest position
1-sigma (m), whether it went to the autopilot, and the tags used.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading

import zenoh


def format_pose(key: str, pose: dict) -> str:
    """One line for a ``tagnav/pose/1`` sample (fields may be null while not tracking)."""
    vehicle = key.split("/")[2]
    n, e, d = pose.get("position_ned") or (math.nan,) * 3
    yaw = math.degrees((pose.get("rpy_ned") or (math.nan,) * 3)[2])
    cov = pose.get("covariance_ned")
    sigma = math.sqrt(max(cov[i][i] for i in range(3))) if cov else math.nan
    t = pose.get("time_us")
    return (f"{vehicle} t={t / 1e6 if t is not None else math.nan:.6f}s {pose.get('state')} "
            f"N={n:+.3f} E={e:+.3f} D={d:+.3f} m yaw={yaw:+.1f} deg sigma={sigma:.3f} m "
            f"sent={pose.get('sent')} tags={pose.get('tags_used')}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447, "
                         "the listen endpoint of configs/default.toml)")
    ap.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file: the whole session "
                    "configuration (TLS, authentication); replaces --connect")
    ap.add_argument("--vehicle", default="*", help="vehicle id (service.vehicle_id; default: every vehicle)")
    ap.add_argument("--count", type=int, default=0, help="exit after this many poses (0: run until Ctrl-C)")
    ap.add_argument("--json", action="store_true", help="print the raw JSON instead")
    args = ap.parse_args(argv)

    # Client mode, explicit endpoints, no multicast scouting: nothing but the given
    # endpoints is contacted (as the service's own [bus] defaults).
    conf = {"mode": "client", "connect": {"endpoints": args.connect or ["tcp/127.0.0.1:7447"]},
            "scouting": {"multicast": {"enabled": False}}}
    if args.zenoh_config and args.connect:
        ap.error("--zenoh-config is the whole session configuration: put the endpoints there, not in --connect")
    try:
        zconf = (zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config
                 else zenoh.Config.from_json5(json.dumps(conf)))
    except Exception as exc:  # zenoh.ZError: unreadable file, bad JSON5, unknown key
        print(f"subscribe_pose: Zenoh config {args.zenoh_config or conf}: {exc}", file=sys.stderr)
        return 2
    key = f"tagnav/v1/{args.vehicle}/pose"
    done = threading.Event()
    lock = threading.Lock()
    seen = 0

    def on_sample(sample) -> None:
        nonlocal seen
        try:
            pose = json.loads(sample.payload.to_bytes())
            line = json.dumps(pose) if args.json else format_pose(str(sample.key_expr), pose)
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            print(f"{sample.key_expr}: not a tagnav/pose/1 payload ({exc})", file=sys.stderr)
            return
        with lock:
            if done.is_set():
                return
            print(line, flush=True)
            seen += 1
            if args.count and seen >= args.count:
                done.set()

    try:
        session = zenoh.open(zconf)
    except Exception as exc:  # zenoh.ZError: no route to any endpoint, TLS files, ...
        print(f"subscribe_pose: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 1
    with session:
        session.declare_subscriber(key, on_sample)
        print(f"# listening on {key}", file=sys.stderr, flush=True)
        try:
            while not done.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())

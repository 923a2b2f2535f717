"""``tagnav demo``: fake vehicle + service on loopback, then a summary."""
from __future__ import annotations


def configure(parser) -> None:
    parser.add_argument("--scenario", default="sls", help="sls, 3dc, sll or a scenario TOML file")
    parser.add_argument("--duration", type=float, default=None, help="seconds to fly (default: the whole scenario)")
    parser.add_argument("--mode", choices=["tie", "ekf"], default="tie", help="filter: TIE-EKF or the plain EKF")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the summary as JSON to this file")


def run(args) -> int:
    print(f"tagnav demo: would fly scenario {args.scenario!r} with the {args.mode} filter "
          "(fake vehicle + service on loopback); the service is not built yet.")
    return 0

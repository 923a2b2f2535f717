"""The ``tagnav`` command line.

Each subcommand lives in its own module, which exposes ``configure(parser)`` (add its
arguments; keep heavy imports out of module scope) and ``run(args) -> int`` (the exit code).
The table below is the only place that lists them.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from gcs import __version__

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("gcs.demo", "fly the fake vehicle against the service on loopback and print a summary"),
    "run": ("gcs.daemon", "run the localization service (the daemon)"),
    "check-config": ("gcs.config", "validate a service config file without starting anything"),
    "fake-vehicle": ("link.fakevehicle.cli", "run the simulated drone (video + MAVLink autopilot)"),
    "montecarlo": ("tools.montecarlo", "run the paper's Monte Carlo study (TIE-EKF vs EKF)"),
    "tags": ("tools.tag_sheets", "write printable AprilTag sheets (PDF) for a tag map"),
    "echo": ("link.bus_cli", "print what is on the Zenoh bus"),
    "router": ("link.bus_cli_router", "open a Zenoh router for a fleet to meet at"),
    "record": ("gcs.record", "record a flight's video and telemetry to a file"),
    "replay": ("gcs.replay", "replay a recorded flight through the estimator offline"),
    "audit": ("tools.audit", "estimate each tag's installation error from a flight"),
}


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:  # the subcommand is not part of this build
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tagnav",
        description="TagNav: AprilTag-based localization for drones without GPS (TIE-EKF, MAVLink, Zenoh).",
    )
    parser.add_argument("--version", action="version", version=f"tagnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        mod = _load(module)
        if mod is None:
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.configure(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0 if args.command is None else 2
    return int(args._run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``tagnav`` command line.

Each subcommand lives in its own module, which exposes ``configure(parser)`` (add its
arguments; keep heavy imports out of module scope) and ``run(args) -> int`` (the exit code).
The table below is the only place that lists them.

Every command reports a problem as one ``tagnav: error: <what, where>`` line on stderr and
exits with the code of its kind (EXIT_* below, listed in ``tagnav --help``).
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback

# One meaning per code in every command (gcs/daemon.py uses the same numbers for `run`).
EXIT_OK = 0
EXIT_FAILURE = 1   # the command ran and failed (audit: tags flagged; echo --query: no reply) or a bug
EXIT_USAGE = 2     # bad arguments, a bad config / map / camera / recording file, a file missing
EXIT_START = 3     # cannot start: a port in use, a device or peer that cannot be reached

ERROR_PREFIX = "tagnav: error: "

EPILOG = f"""exit codes (the same in every command):
  {EXIT_OK}  success
  {EXIT_FAILURE}  the command ran and failed (audit: a tag flagged as moved; echo --query: no
     reply), or an unexpected error (a bug: the traceback is printed)
  {EXIT_USAGE}  bad usage or bad input: an argument, a config, camera, map, scenario or
     recording file that is missing or invalid
  {EXIT_START}  cannot start: a port in use, a device or Zenoh peer that cannot be reached

errors print one line on stderr: {ERROR_PREFIX}<what was wrong, where>
'tagnav COMMAND --help' describes a command."""

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("gcs.demo", "fly the fake vehicle against the service on loopback and print a summary"),
    "run": ("gcs.daemon", "run the localization service (the daemon)"),
    "check-config": ("gcs.check_config", "validate a service config file without starting anything"),
    "init": ("gcs.init", "write a site config, camera calibration and tag map to start from"),
    "fake-vehicle": ("link.fakevehicle.cli", "run the simulated drone (video + MAVLink autopilot)"),
    "montecarlo": ("gcs.study.montecarlo", "run the paper's Monte Carlo study (TIE-EKF vs EKF)"),
    "tags": ("gcs.study.tag_sheets", "write printable AprilTag sheets (PDF) for a tag map"),
    "echo": ("link.bus_cli", "print what is on the Zenoh bus"),
    "router": ("link.bus_cli_router", "open a Zenoh router for a fleet to meet at"),
    "record": ("gcs.record_cmd", "record a flight's video and telemetry to a file"),
    "replay": ("gcs.replay", "replay a recorded flight through the estimator offline"),
    "convert": ("gcs.convert", "convert a .tnrec recording to MCAP (Foxglove)"),
    "audit": ("gcs.study.audit", "estimate each tag's installation error from a flight"),
    "survey": ("gcs.survey", "survey the tags' poses and their Sigma_tau from a walk-through (bundle adjustment)"),
    "calibrate": ("gcs.calibrate", "calibrate the camera from a video, images or a recording of a board"),
    "sitl": ("gcs.sitl", "fly a site against a real ArduCopter SITL (its EKF3) or PX4 SITL (EKF2) and score it against the truth"),
}


def error(message: str, code: int = EXIT_USAGE) -> int:
    """Print ``tagnav: error: message`` on stderr; returns ``code`` for ``return error(...)``."""
    print(f"{ERROR_PREFIX}{message}", file=sys.stderr, flush=True)
    return code


def describe_os_error(exc: OSError, path=None) -> str:
    """'<file>: no such file or directory' instead of Python's "[Errno 2] ...: '<file>'"."""
    name = exc.filename if exc.filename is not None else path
    what = (exc.strerror or str(exc)).lower() if exc.strerror else str(exc)
    return f"{name}: {what}" if name is not None else what


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (durations, rates)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"{text} must be a number above 0")
    return value


class Parser(argparse.ArgumentParser):
    """argparse with the one error prefix: ``tagnav: error: <command>: <message>``, exit 2."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        command = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        self.exit(EXIT_USAGE, f"{ERROR_PREFIX}{command + ': ' if command else ''}{message}\n")


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:  # the subcommand is not part of this build
            return None
        raise


class _Version(argparse.Action):
    """``--version``, the package's version read only when asked for (``gcs.__version__``)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import gcs

        print(f"tagnav {gcs.__version__}")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of ``only`` that one (its module alone is imported: a
    ``tagnav run`` started in flight does not wait for the other commands' imports)."""
    parser = Parser(
        prog="tagnav",
        description="TagNav: AprilTag-based localization for drones without GPS (TIE-EKF, MAVLink, Zenoh).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_Version, help="show the program's version number and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, (module, help_text) in COMMANDS.items():
        if only is not None and name != only:
            continue
        mod = _load(module)
        if mod is None:
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.configure(p)
        p.set_defaults(_run=mod.run)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The command ``argv`` names, if no option before it asks for the whole help."""
    for a in argv:
        if a in ("-h", "--help"):
            return None
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command_of(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):  # no command: a usage error, with the help to fix it
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: keep the traceback for the report, end with the one error line
        traceback.print_exc()
        return error(f"unexpected {type(exc).__name__} in '{args.command}': {exc}", EXIT_FAILURE)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

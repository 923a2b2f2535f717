"""``tagnav record --config FILE --out flight.mcap [--duration S]``: the service (``tagnav run``,
gcs/daemon.py) with a recording on, in the format the file name asks for (gcs/assembly.py
``open_recorder``: ``.mcap`` or ``.tnrec``).
"""
from __future__ import annotations

import argparse

from gcs import daemon
from gcs.cli import positive_float

def configure(parser) -> None:
    parser.add_argument("--config", default=None, help="service config (default: configs/default.toml)")
    parser.add_argument("--out", required=True, help="recording file to write (.mcap or .tnrec)")
    parser.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")


def run(args) -> int:
    """Run the service with recording on (like ``tagnav run``)."""
    ns = argparse.Namespace(config=args.config, log_format=None, duration=args.duration)
    return daemon.run(ns, record_to=args.out)

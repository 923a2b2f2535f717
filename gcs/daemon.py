"""``tagnav run``: the localization daemon.

Exit codes: 0 stopped by SIGINT/SIGTERM (clean), 2 configuration error, 3 could not start
(a port in use, a device missing), 1 unexpected failure.
"""
from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time

from gcs.cli import positive_float
from gcs.config import ConfigError, load_config, parse_video_uri

EXIT_OK, EXIT_FAILURE, EXIT_CONFIG, EXIT_START = 0, 1, 2, 3


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = dict(time=round(record.created, 3), level=record.levelname.lower(), logger=record.name,
                   message=record.getMessage())
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


def setup_logging(fmt: str = "plain", level: str = "info") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if fmt == "json" else
                         logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


def ports_in_use(cfg) -> str | None:
    """Which UDP port of ``mavlink.url`` (udpin) or ``video.source`` (udp://, rtp://) another
    process holds, if any. pymavlink binds with SO_REUSEADDR, with which Linux lets a second
    UDP socket share the port and steal its datagrams; a probe bound without it fails while
    any socket holds the port. Checked just before the sockets open."""
    import errno
    import socket

    from link.mavlink import parse_url

    wanted = []
    device, _ = parse_url(cfg.mavlink.url)
    scheme, _, rest = device.partition(":")
    if scheme == "udpin":
        host, _, port = rest.rpartition(":")
        wanted.append(("mavlink.url", cfg.mavlink.url, host, int(port)))
    kind, target, _ = parse_video_uri(cfg.video.source)
    if kind in ("udp", "rtp"):
        wanted.append(("video.source", cfg.video.source, target[0], int(target[1])))
    for key, value, host, port in wanted:
        if port == 0:
            continue
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (f"{key} {value!r}: UDP port {port} is already in use ({exc.strerror}: another "
                        "process holds it, e.g. a second TagNav service)")
        finally:
            probe.close()
    return None


def configure(parser) -> None:
    parser.add_argument("--config", default=None, help="config file (default: configs/default.toml)")
    parser.add_argument("--log-format", choices=["plain", "json"], default=None, help="override service.log_format")
    parser.add_argument("--duration", type=positive_float, default=None,
                        help="stop by itself after this many seconds (> 0)")


def run(args, record_to=None) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    setup_logging(args.log_format or cfg.service.log_format, cfg.service.log_level)
    log = logging.getLogger("tagnav")
    stop = threading.Event()

    def _on_signal(signum, _frame):
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    from gcs.service import Service

    try:
        recorder = None
        if record_to:  # tagnav record; otherwise the service honours service.record itself
            from gcs.assembly import open_recorder
            from gcs.recording import recorder_video

            recorder = open_recorder(record_to, cfg, video=recorder_video(cfg.video.source))
        svc = Service(cfg, recorder=recorder)
    except (ValueError, OSError) as exc:  # a calibration or map that does not load
        log.error("%s", exc)
        return EXIT_CONFIG
    from link.mavlink import MavlinkError

    busy = ports_in_use(cfg)
    if busy:
        log.error("cannot start: %s", busy)
        svc.stop(timeout=1.0)
        return EXIT_START
    try:
        svc.start()
    except (OSError, ValueError, MavlinkError) as exc:  # a port in use, a device missing, a bad URI
        log.error("cannot start: %s", exc)
        svc.stop(timeout=1.0)
        return EXIT_START
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stop.is_set():
            stop.wait(0.2)
            if t_end is not None and time.monotonic() >= t_end:
                break
    except Exception:  # pragma: no cover
        log.exception("unexpected failure")
        svc.stop()
        return EXIT_FAILURE
    t0 = time.monotonic()
    svc.stop(timeout=1.5)
    log.info("stopped in %.2f s; final status: %s", time.monotonic() - t0, json.dumps(svc.status(), default=str))
    return EXIT_OK

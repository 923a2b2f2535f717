"""``tagnav run``: the localization daemon.

Exit codes: 0 stopped by SIGINT/SIGTERM or ``--duration`` (clean), 2 configuration error or
video files that are not usable video (every camera's source a ``file:`` that ended with
``video_error``: there is nothing left to run on), 3 could not start (a port in use, a device
missing), 1 unexpected failure.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

from gcs.cli import positive_float
from gcs.config import Config, ConfigError, load_config, parse_video_uri
from link.video import VideoSource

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


def ports_in_use(cfg: Config) -> str | None:
    """Which UDP port of ``mavlink.url`` (udpin) or ``video.source`` (udp://, rtp://) another
    process holds, if any. pymavlink binds with SO_REUSEADDR, with which Linux lets a second
    UDP socket share the port and steal its datagrams; a probe bound without it fails while
    any socket holds the port. Checked just before the sockets open."""
    import errno
    import socket

    from link.mavlink import parse_url

    wanted: list[tuple[str, str, str, int]] = []   # (key, value, host, port)
    device, _ = parse_url(cfg.mavlink.url)
    scheme, _, rest = device.partition(":")
    if scheme == "udpin":
        host, _, port_text = rest.rpartition(":")
        wanted.append(("mavlink.url", cfg.mavlink.url, host, int(port_text)))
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


def video_files_failed(videos: Sequence[VideoSource]) -> str | None:
    """Why the service has no video left, when every source is a ``file:`` that ended with an
    error (``video_error``, named per camera); None while any source runs or ended cleanly."""
    if not videos or not all(v.kind == "file" and v.state == "ended" and v.video_error for v in videos):
        return None
    return "; ".join(str(v.video_error) for v in videos)


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc; None elsewhere): the interpreter's start
    and the imports before the first log line."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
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
    age = process_age_s()
    # where a start's time goes (a restart in flight is a gap in the estimates): the imports,
    # the core, the link / bus / video; the link and the service log the vehicle, clock and video
    log.info("starting: pid %d, %s after the process started (interpreter and imports)", os.getpid(),
             "?" if age is None else f"{age:.2f} s")
    t_start = time.monotonic()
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
    t_built = time.monotonic()
    log.info("service built (camera, map, detector, filter) in %.2f s", t_built - t_start)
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
    log.info("MAVLink, bus and video started in %.2f s", time.monotonic() - t_built)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    failed = None
    try:
        while not stop.is_set():
            stop.wait(0.2)
            failed = video_files_failed(svc.videos)
            if failed or (t_end is not None and time.monotonic() >= t_end):
                break
    except Exception:  # pragma: no cover
        log.exception("unexpected failure")
        svc.stop()
        return EXIT_FAILURE
    t0 = time.monotonic()
    svc.stop(timeout=1.5)
    log.info("stopped in %.2f s; final status: %s", time.monotonic() - t0, json.dumps(svc.status(), default=str))
    if failed:
        log.error("no usable video: %s", failed)
        return EXIT_CONFIG
    return EXIT_OK

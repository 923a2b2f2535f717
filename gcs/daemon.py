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
STOP_POLL_S = 0.05   # how often the main loop looks for a signal (a restart waits on it)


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


def load_reset_counter(path: str, log: logging.Logger) -> int | None:
    """The ``reset_counter`` a previous run left in its ``--state`` file; None when there is
    none (a first start) or it cannot be read (said in the log: the run then starts at 0)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("--state %s: cannot read it (%s); reset_counter starts at 0", path, exc)
        return None
    n = data.get("reset_counter") if isinstance(data, dict) else None
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 255:
        log.warning("--state %s: reset_counter %r is not a count 0-255; reset_counter starts at 0", path, n)
        return None
    return n


def save_reset_counter(path: str, n: int) -> None:
    """Write the ``--state`` file (a whole file or none: a crash mid-write leaves the old one)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(dict(reset_counter=int(n)), f)
        f.write("\n")
    os.replace(tmp, path)


def _carry_reset_counter(core, path: str, log: logging.Logger) -> bool:
    """Start ``core`` at the count the previous run left in ``path`` and write it back; False
    when the file cannot be written (said in the log)."""
    # its first initialisation does not increment the count, so the autopilot sees no change
    # (ArduPilot resets its position on a change) unless this run re-initialises after `lost`
    # as the previous one would have
    carried = load_reset_counter(path, log)
    if carried is not None:
        core.reset_counter = carried
        log.info("reset_counter %d carried over from %s", carried, path)
    try:
        save_reset_counter(path, core.reset_counter)
    except OSError as exc:
        log.error("cannot start: --state %s: %s", path, exc)
        return False
    return True


def _save_state(path: str, n: int, log: logging.Logger) -> None:
    try:
        save_reset_counter(path, n)
    except OSError as exc:   # the service keeps running; the next start may reset the autopilot's position
        log.error("--state %s: cannot write reset_counter %d: %s", path, n, exc)


def configure(parser) -> None:
    parser.add_argument("--config", default=None, help="config file (default: configs/default.toml)")
    parser.add_argument("--log-format", choices=["plain", "json"], default=None, help="override service.log_format")
    parser.add_argument("--duration", type=positive_float, default=None,
                        help="stop by itself after this many seconds (> 0)")
    parser.add_argument("--state", default=None, metavar="FILE",
                        help="keep reset_counter in FILE across restarts (a restart then does not reset "
                             "the autopilot's position: docs/service.md, 'Restarts')")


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
    idle = threading.Event()   # never set: the main loop's sleep
    received: list[int] = []

    def _on_signal(signum, _frame):
        # only a list append: the handler runs between two bytecodes of the main thread, which
        # may hold a lock at that moment (Event.wait holds its condition's while it returns;
        # Event.set here waited on it for ever, a hang until systemd's SIGKILL)
        received.append(signum)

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
    state = getattr(args, "state", None)
    if state and not _carry_reset_counter(svc.core, state, log):
        svc.stop(timeout=1.0)
        return EXIT_START
    saved = svc.core.reset_counter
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
        while not received:
            idle.wait(STOP_POLL_S)
            if state and svc.core.reset_counter != saved:
                saved = svc.core.reset_counter
                _save_state(state, saved, log)
            failed = video_files_failed(svc.videos)
            if failed or (t_end is not None and time.monotonic() >= t_end):
                break
    except Exception:  # pragma: no cover
        log.exception("unexpected failure")
        svc.stop()
        return EXIT_FAILURE
    if received:
        log.info("signal %s: shutting down", signal.Signals(received[0]).name)
    t0 = time.monotonic()
    svc.stop(timeout=1.5)
    if state and svc.core.reset_counter != saved:
        _save_state(state, svc.core.reset_counter, log)
    log.info("stopped in %.2f s; final status: %s", time.monotonic() - t0, json.dumps(svc.status(), default=str))
    if failed:
        log.error("no usable video: %s", failed)
        return EXIT_CONFIG
    return EXIT_OK

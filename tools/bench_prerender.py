"""The fake vehicle's own CPU in a flight, live against pre-encoded, and the cache's cost.

Flies the scenario's fake vehicle alone (its video to a UDP sink on loopback, its MAVLink to
a port nobody reads), in this process, and prints for each mode the process's CPU time
(getrusage, user + system) over the flight, its wall time, the frames sent and the camera's
latest frame. ``preencode, miss`` renders and encodes before take-off into an empty cache,
``preencode, hit`` reads that entry. Run in turn several times: the machine's load moves the
live row (a starved camera skips frames) and not the pre-encoded ones.

    python tools/bench_prerender.py --scenario sls --duration 20
"""
from __future__ import annotations

import argparse
import logging
import resource
import socket
import tempfile
import threading
import time


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def fly_alone(scenario: str, duration: float, cache: str | None, preencode: bool) -> dict:
    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    stop = threading.Event()

    def drain() -> None:
        sink.settimeout(0.2)
        while not stop.is_set():
            try:
                sink.recv(65536)
            except (TimeoutError, OSError):
                pass

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    fv = FakeVehicle(load_scenario(scenario), VehicleOptions(
        video_url=f"udp://127.0.0.1:{sink.getsockname()[1]}", mavlink_url="udpout:127.0.0.1:9",
        duration=duration, preencode=preencode, video_cache=cache))
    c0, w0 = _cpu_s(), time.perf_counter()
    fv.prepare()
    c1, w1 = _cpu_s(), time.perf_counter()
    fv.start()
    fv.wait()
    fv.stop()
    c2, w2 = _cpu_s(), time.perf_counter()
    stop.set()
    th.join(1.0)
    sink.close()
    s = fv.summary()
    return dict(prepare_cpu_s=c1 - c0, prepare_wall_s=w1 - w0, flight_cpu_s=c2 - c1, flight_wall_s=w2 - w1,
                frames=s["frames_sent"], late=s.get("camera_late_max_s"), gap=s["camera_gap_max_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="sls")
    ap.add_argument("--duration", type=float, default=20.0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory(prefix="tagnav-video-") as cache:
        rows = [("live", fly_alone(args.scenario, args.duration, None, False)),
                ("preencode, miss", fly_alone(args.scenario, args.duration, cache, True)),
                ("preencode, hit", fly_alone(args.scenario, args.duration, cache, True))]
    print(f"{args.scenario}, {args.duration:g} s flight, the fake vehicle alone in this process")
    print(f"{'mode':<16} {'before take-off':>22} {'flight CPU':>11} {'of a core':>10} {'frames':>7} "
          f"{'longest gap':>12} {'latest frame':>13}")
    for name, r in rows:
        late = "" if r["late"] is None else f"{r['late'] * 1e3:.0f} ms"
        print(f"{name:<16} {r['prepare_wall_s']:>8.2f} s ({r['prepare_cpu_s']:>6.2f} s CPU) "
              f"{r['flight_cpu_s']:>9.2f} s {100 * r['flight_cpu_s'] / r['flight_wall_s']:>8.1f} % "
              f"{r['frames']:>7} {r['gap'] * 1e3:>9.0f} ms {late:>13}")


if __name__ == "__main__":
    main()

"""``tagnav fake-vehicle``: fly a scenario as a simulated drone on loopback."""
from __future__ import annotations

import json
import logging
import signal
import sys
import threading


def configure(parser) -> None:
    parser.add_argument("--scenario", default="sls", help="sls, 3dc, sll or a scenario TOML file")
    parser.add_argument("--install", default=None, help="perturb the tags with this install level of the scenario (e.g. all-high)")
    parser.add_argument("--mavlink", default="udpout:127.0.0.1:14550", help="where the autopilot side sends (the service's udpin)")
    parser.add_argument("--video", default="udp://127.0.0.1:5600", help="where the H.264 stream goes")
    parser.add_argument("--duration", type=float, default=None, help="seconds to fly (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--flavour", choices=["ardupilot", "px4"], default="ardupilot")
    parser.add_argument("--bus-connect", action="append", default=[], help="Zenoh endpoint to publish truth on (e.g. tcp/127.0.0.1:7447)")
    parser.add_argument("--vehicle-id", default="drone1")
    parser.add_argument("--report", default=None, help="write the summary and per-estimate trace as JSON here")


def run(args) -> int:
    from link.fakevehicle.scenario import ScenarioError, load_scenario
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        sc = load_scenario(args.scenario)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bus = None
    if args.bus_connect:
        from link.bus import Bus, BusConfig

        bus = Bus(BusConfig(mode="client" if args.bus_connect else "peer", connect=args.bus_connect), args.vehicle_id)
    host_port = args.mavlink.split(":", 1)[1].rsplit(":", 1)
    opts = VehicleOptions(mavlink_url=args.mavlink, video_url=args.video, install_level=args.install, seed=args.seed,
                          flavour=args.flavour, duration=args.duration, vehicle_id=args.vehicle_id, bus=bus,
                          corrupt_target=(host_port[0], int(host_port[1])))
    try:
        fv = FakeVehicle(sc, opts)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    fv.start()
    while not stop.is_set() and not fv.wait(timeout=0.2):
        pass
    fv.stop()
    if bus is not None:
        bus.close()
    summary = fv.summary()
    if args.report:
        fv.write_report(args.report)
    print(json.dumps(summary, indent=1))
    return 0

"""``tagnav fake-vehicle``: fly a scenario as a simulated drone on loopback."""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading


def configure(parser) -> None:
    parser.add_argument("--scenario", default="sls", help="sls, 3dc, sll or a scenario TOML file")
    parser.add_argument("--install", default=None, help="perturb the tags with this install level of the scenario (e.g. all-high)")
    parser.add_argument("--mavlink", default="udpout:127.0.0.1:14550", help="where the autopilot side sends (the service's udpin)")
    parser.add_argument("--video", default="udp://127.0.0.1:5600",
                        help="where the H.264 stream goes; rtsp://HOST:PORT/PATH serves it over RTSP, as an IP camera")
    parser.add_argument("--camera-video", action="append", default=[], metavar="NAME=URL",
                        help="where the scenario's extra camera NAME streams (default: the --video port + its "
                             "port_offset); repeatable")
    parser.add_argument("--duration", type=float, default=None, help="seconds to fly (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the sensor noise and of the tag perturbation (same seed, same flight; default 0)")
    parser.add_argument("--flavour", choices=["ardupilot", "px4"], default="ardupilot",
                        help="autopilot the HEARTBEAT announces (MAV_AUTOPILOT_ARDUPILOTMEGA or _PX4; default ardupilot); "
                             "--time-rules picks how it fuses estimates")
    parser.add_argument("--autopilot", choices=["ideal", "gps-denied"], default="ideal",
                        help="what the autopilot reports: ideal (truth + white noise, default) or gps-denied "
                             "(its INS: a simulated ICM-42688-P IMU fused with the vision it receives; "
                             "HIGHRES_IMU carries the IMU samples)")
    parser.add_argument("--time-rules", choices=["ideal", "px4", "ardupilot"], default="ideal",
                        help="when the autopilot fuses an estimate: ideal (its usec as is), px4 (Timesync, "
                             "TIMESYNC requests at 10 Hz), ardupilot (jitter correction, VISO_DELAY_MS)")
    parser.add_argument("--ev-delay-ms", type=float, default=None,
                        help="EKF2_EV_DELAY (px4, default 0) or VISO_DELAY_MS (ardupilot, default 10)")
    parser.add_argument("--link", choices=["none", "wifi", "radio", "lossy"], default="none",
                        help="emulate this link between vehicle and service (loopback relay)")
    parser.add_argument("--camera-pts-offset", type=float, default=None, metavar="S",
                        help="camera PTS = vehicle clock + S seconds (e.g. 3600)")
    parser.add_argument("--camera-pts-start", type=float, default=None, metavar="S",
                        help="camera PTS on its own clock starting at S at the first frame (0: like GStreamer)")
    parser.add_argument("--camera-drift-ppm", type=float, default=None, help="camera clock drift against the vehicle's")
    parser.add_argument("--reboot", type=float, action="append", default=[], metavar="T",
                        help="reboot the autopilot at flight time T (boot clock back to 0); repeatable")
    parser.add_argument("--reboot-silence", type=float, default=0.5, metavar="S",
                        help="seconds without telemetry or video after a reboot")
    parser.add_argument("--bus-connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to publish truth on (e.g. tcp/127.0.0.1:7447; repeatable)")
    parser.add_argument("--vehicle-id", default="drone1",
                        help="vehicle id of the truth it publishes on the bus: tagnav/v1/<id>/truth (default drone1)")
    parser.add_argument("--report", default=None, help="write the summary and per-estimate trace as JSON here")
    parser.add_argument("--ready-file", default=None, metavar="PATH",
                        help="create this file at take-off (after a pre-encoded flight's video is ready)")
    parser.add_argument("--preencode", action="store_true",
                        help="render and encode the whole flight's video before take-off, then only send it at the "
                             "capture times (the flight does not depend on this machine's CPU)")
    parser.add_argument("--video-cache", default=None, metavar="DIR",
                        help="folder of pre-encoded flight videos, keyed by what determines them (implies --preencode; "
                             "default: $TAGNAV_VIDEO_CACHE)")


def run(args) -> int:
    from link.fakevehicle.scenario import ScenarioError, load_scenario
    from link.fakevehicle.vehicle import VIDEO_CACHE_ENV, FakeVehicle, VehicleOptions

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        sc = load_scenario(args.scenario)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    videos = {}
    for item in args.camera_video:
        name, sep, url = item.partition("=")
        if not sep or not name or not url:
            print(f"tagnav: error: --camera-video {item!r}: expected NAME=URL (e.g. down=udp://127.0.0.1:5601)",
                  file=sys.stderr)
            return 2
        videos[name] = url
    bus = None
    if args.bus_connect:
        from link.bus import Bus, BusConfig

        bus = Bus(BusConfig(mode="client" if args.bus_connect else "peer", connect=args.bus_connect), args.vehicle_id)
    host_port = args.mavlink.split(":", 1)[1].rsplit(":", 1)
    rtsp, video_url = None, args.video
    if video_url.startswith("rtsp://"):  # the camera as an RTSP server (link/fakevehicle/rtsp.py)
        from link.fakevehicle.rtsp import serve

        try:
            rtsp, video_url = serve(video_url)
        except ValueError as exc:
            print(f"tagnav: error: {exc}", file=sys.stderr)
            return 2
    opts = VehicleOptions(mavlink_url=args.mavlink, video_url=video_url, install_level=args.install, seed=args.seed,
                          flavour=args.flavour, duration=args.duration, vehicle_id=args.vehicle_id, bus=bus,
                          corrupt_target=(host_port[0], int(host_port[1])), time_rules=args.time_rules,
                          ev_delay_ms=args.ev_delay_ms, link=None if args.link == "none" else args.link,
                          camera_pts_offset_s=args.camera_pts_offset, camera_pts_start_s=args.camera_pts_start,
                          camera_drift_ppm=args.camera_drift_ppm, reboots=tuple(args.reboot),
                          reboot_silence_s=args.reboot_silence, autopilot=args.autopilot, camera_videos=videos,
                          preencode=args.preencode, video_cache=args.video_cache or os.environ.get(VIDEO_CACHE_ENV) or None)
    try:
        fv = FakeVehicle(sc, opts)
        fv.prepare()
    except ValueError as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    fv.start()
    if args.ready_file:
        with open(args.ready_file, "w") as f:
            f.write(f"{fv.flight_time():.3f}\n")
    while not stop.is_set() and not fv.wait(timeout=0.2):
        pass
    fv.stop()
    if rtsp is not None:
        rtsp.close()
    if bus is not None:
        bus.close()
    summary = fv.summary()
    if args.report:
        fv.write_report(args.report)
    print(json.dumps(summary, indent=1))
    return 0

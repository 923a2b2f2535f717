"""Benchmark TagNav over emulated links with each autopilot's time rules.

    python tools/bench_link.py [--duration 30] [--profiles none,wifi,radio,lossy] [--flavours px4,ardupilot]
                               [--reboot-at 15] [--camera-offset 3600 --camera-timestamps MODE]

One SLS flight per profile (``link.fakevehicle.netem``: wifi 30 +/- 8 ms 1 % loss; radio
57.6 kbit/s telemetry, 150 ms, 3 % loss, video on a 20 ms WiFi; lossy 10 % loss in
bursts) and flavour (``link.fakevehicle.timerules``: PX4's Timesync with sync_stamp, or
ArduPilot's jitter correction with VISO_DELAY_MS), scored as the autopilot fuses each
estimate: RMSE at the fusion time, estimates at a wrong time (fusion time > 20 ms off the
capture time, or from the future), latency (arrival - fusion time: what EKF2_EV_DELAY /
VISO_DELAY_MS must cover), the service's timesync (time until it says converged, offset
error against the true offset at the end), the autopilot's own filter (PX4: converged
at, samples), and the telemetry bytes per second each way (what the requested rates cost
on the radio). With ``--reboot-at T`` each flavour also flies wifi with an autopilot
reboot at T: the first estimate on the new clock (s after the reboot) and the worst error
in the 5 s after it. ``--camera-offset S`` adds a wifi row per flavour whose camera PTS is
the vehicle clock + S, with ``video.timestamps`` = ``--camera-timestamps``.

PX4 converges only after 500 TIMESYNC samples with a round trip under 10 ms (50 s at
10 Hz): fly ``--duration 75`` to see it; on wifi and radio it never converges and stamps
on arrival.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np


def _true_offset_us(vehicle: dict) -> float:
    """Vehicle clock - CLOCK_MONOTONIC (the service's clock), from the vehicle's own report."""
    c = vehicle["clock"]
    return -c["boot_monotonic_s"] * 1e6 + c["offset_us"]


def run_one(profile: str, flavour: str, duration: float, seed: int, reboot_at: float | None = None,
            camera_offset: float | None = None, camera_timestamps: str | None = None,
            ev_delay_ms: float | None = None) -> dict:
    from gcs.demo import fly

    samples = []

    def monitor(svc):
        try:
            m = (svc.status().get("mavlink") or {})
        except Exception:   # a status that cannot be read is a missing sample, not a failed run
            return
        samples.append((time.monotonic(), m.get("timesync_offset_us"), bool(m.get("timesync_converged")),
                        m.get("rtt_ms_p50"), m.get("rtt_ms_p95"), m.get("timesync_uncertainty_us")))

    vargs = []
    if reboot_at is not None:
        vargs += ["--reboot", str(reboot_at)]
    overrides = {}
    if ev_delay_ms is not None:
        vargs += ["--ev-delay-ms", f"{ev_delay_ms:.1f}"]
    if camera_offset is not None:
        vargs += ["--camera-pts-offset", str(camera_offset)]
        if camera_timestamps:
            overrides["video.timestamps"] = camera_timestamps
    r = fly("sls", duration=duration, seed=seed, log=lambda *_: None, monitor=monitor,
            link=None if profile == "none" else profile, flavour=flavour, vehicle_args=vargs, overrides=overrides)
    v = r["vehicle"]
    ap = v.get("autopilot") or {}
    true_off = _true_offset_us(v)
    t0 = v["clock"]["t0_monotonic_s"]
    conv = next((t - t0 for (t, off, c, *_rest) in samples if c), None)
    last = [off for (_, off, *_rest) in samples[-4:] if off is not None]
    off_err_ms = abs(float(np.median(last)) - true_off) / 1e3 if last else None
    rtt = samples[-1][3:5] if samples else (None, None)
    ln = v.get("link") or {}
    mav = ln.get("mavlink") or {}
    reb = (v.get("reboots") or [None])[0]
    return dict(profile=profile, flavour=flavour, estimates=v.get("estimates", 0), frames=v["frames_sent"],
                rmse=ap.get("position_rmse_m"), rmse_sender=v.get("position_rmse_m"),
                wrong=ap.get("wrong_time"), future=ap.get("from_the_future"),
                terr50=ap.get("time_error_ms_p50"), terr95=ap.get("time_error_ms_p95"),
                lat50=ap.get("latency_ms_p50"), e2e50=v.get("latency_ms_p50"),
                ts_conv=conv, off_err_ms=off_err_ms, rtt50=rtt[0], rtt95=rtt[1],
                ap_conv=ap.get("converged_at_s"), ap_samples=ap.get("timesync_samples"),
                up_bps=(mav.get("up") or {}).get("bytes_per_s_in"), down_bps=(mav.get("down") or {}).get("bytes_per_s_in"),
                queue_drops=(mav.get("up") or {}).get("dropped_queue"),
                reboot_first=reb and reb.get("first_estimate_s"), reboot_max=reb and reb.get("max_error_5s_m"),
                state=r["service"].get("state"), ev_delay=ap.get("ev_delay_ms"),
                after_conv=ap.get("after_convergence"))


def _f(x, fmt):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--profiles", default="none,wifi,radio,lossy")
    ap.add_argument("--flavours", default="px4,ardupilot")
    ap.add_argument("--reboot-at", type=float, default=None, help="also fly wifi with a reboot at this flight time")
    ap.add_argument("--camera-offset", type=float, default=None, help="also fly wifi with PTS = vehicle clock + S")
    ap.add_argument("--camera-timestamps", default=None, help="video.timestamps for the camera-offset rows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tune", action="store_true",
                    help="fly each profile/flavour again with EKF2_EV_DELAY = the measured capture-to-arrival "
                         "latency (PX4, arrival stamping) or VISO_DELAY_MS = 10 + the measured fusion-time error "
                         "(ArduPilot, at most 250)")
    args = ap.parse_args(argv)
    runs = [(p, fl, {}) for p in args.profiles.split(",") for fl in args.flavours.split(",")]
    if args.reboot_at is not None:
        runs += [("wifi", fl, dict(reboot_at=args.reboot_at)) for fl in args.flavours.split(",")]
    if args.camera_offset is not None:
        runs += [("wifi", fl, dict(camera_offset=args.camera_offset, camera_timestamps=args.camera_timestamps))
                 for fl in args.flavours.split(",")]
    rows = []
    for p, fl, kw in runs:
        label = p + (" +reboot" if "reboot_at" in kw else "") + (" +pts" if "camera_offset" in kw else "")
        print(f"flying {args.duration:.0f} s: {label} / {fl} ...", file=sys.stderr)
        try:
            row = run_one(p, fl, args.duration, args.seed, **kw)
        except (RuntimeError, ValueError, OSError) as exc:
            row = dict(profile=p, flavour=fl, error=str(exc).splitlines()[0][:80])
        row["label"] = label
        rows.append(row)
        if args.tune and not kw and "error" not in row and row.get("e2e50") is not None:
            ev = row["e2e50"] if fl == "px4" else min(250.0, 10.0 + (row["terr50"] or 0.0))
            print(f"flying {args.duration:.0f} s: {label} / {fl}, EV delay {ev:.0f} ms ...", file=sys.stderr)
            try:
                tuned = run_one(p, fl, args.duration, args.seed, ev_delay_ms=ev)
            except (RuntimeError, ValueError, OSError) as exc:
                tuned = dict(profile=p, flavour=fl, error=str(exc).splitlines()[0][:80])
            tuned["label"] = f"{p} d={ev:.0f}"
            rows.append(tuned)
    print(f"\nlink benchmark, SLS, {args.duration:.0f} s per flight; errors and times as the autopilot fuses them\n")
    hdr = (f"{'link':>13} {'flavour':>9} {'est.':>5} {'RMSE cm':>7} {'(usec)':>7} {'wrong t':>7} {'future':>6} "
           f"{'|dt| p50/95 ms':>14} {'lat p50 ms':>10} {'e2e p50':>7} {'ts conv s':>9} {'off err ms':>10} "
           f"{'RTT p50/95 ms':>13} {'AP conv s / n':>13} {'tlm B/s up/down':>15} {'reboot 1st s / max m':>20} {'state':>10}")
    print(hdr)
    for r in rows:
        if "error" in r:
            print(f"{r['label']:>13} {r['flavour']:>9}  error: {r['error']}")
            continue
        print(f"{r['label']:>13} {r['flavour']:>9} {r['estimates']:5d} {_f(r['rmse'] and r['rmse'] * 100, '{:7.2f}')} "
              f"{_f(r['rmse_sender'] and r['rmse_sender'] * 100, '{:7.2f}')} {_f(r['wrong'], '{:7d}')} "
              f"{_f(r['future'], '{:6d}')} {_f(r['terr50'], '{:6.1f}')}/{_f(r['terr95'], '{:<7.1f}')} "
              f"{_f(r['lat50'], '{:10.1f}')} "
              f"{_f(r['e2e50'], '{:7.1f}')} {_f(r['ts_conv'], '{:9.1f}')} {_f(r['off_err_ms'], '{:10.2f}')} "
              f"{_f(r['rtt50'], '{:6.1f}')}/{_f(r['rtt95'], '{:<6.1f}')} {_f(r['ap_conv'], '{:7.1f}')} / {_f(r['ap_samples'], '{:<3d}')} "
              f"{_f(r['up_bps'], '{:7.0f}')}/{_f(r['down_bps'], '{:<7.0f}')} "
              f"{_f(r['reboot_first'], '{:9.2f}')} / {_f(r['reboot_max'], '{:<8.3f}')} {str(r['state']):>10}")
    for r in rows:
        a = r.get("after_conv")
        if a:
            print(f"{r['label']} / {r['flavour']} after PX4's timesync converged: {a['estimates']} estimates, "
                  f"{a['wrong_time']} at a wrong time, RMSE {a['position_rmse_m'] * 100:.2f} cm, "
                  f"|dt| p95 {a['time_error_ms_p95']:.1f} ms")
    print("\nRMSE cm: at the autopilot's fusion time (usec: at the sender's own time of validity); wrong t: "
          "fusion time > 20 ms off the capture time or from the future; lat: arrival - fusion time; "
          "e2e: arrival - usec; ts conv: the service's timesync converged (s after the flight start); "
          "off err: its offset against the true one at the end; AP conv / n: PX4's own filter converged "
          "(s after the flight start) / the TIMESYNC samples it used (500 to converge)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

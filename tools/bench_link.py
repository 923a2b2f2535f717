"""Benchmark TagNav over emulated links with each autopilot's time rules.

    python tools/bench_link.py [--duration 30] [--profiles none,wifi,radio,lossy] [--flavours px4,ardupilot]
                               [--send-delay-ms wifi=120,radio=70] [--ev-delay-ms wifi/px4=150,radio/ardupilot=210]
                               [--reboot-at 45] [--camera-offset 3600 --camera-timestamps mapped]
                               [--camera-latency-ms 15] [--tune]

One SLS flight per profile (``link.fakevehicle.netem``: wifi 30 +/- 8 ms 1 % loss; radio
57.6 kbit/s telemetry, 150 ms, 3 % loss, video on a 20 ms WiFi; lossy 10 % loss in
bursts) and flavour (``link.fakevehicle.timerules``: PX4's Timesync with sync_stamp, or
ArduPilot's jitter correction with VISO_DELAY_MS), scored as the autopilot fuses each
estimate: RMSE at the fusion time, estimates at a wrong time (fusion time > 20 ms off the
capture time, or from the future), the time error |dt| (p95, max), latency (arrival -
fusion time: what EKF2_EV_DELAY / VISO_DELAY_MS must cover), the service's timesync (time
until it says converged, offset error against the true offset at the end), the autopilot's
own filter (PX4: converged at, samples), the telemetry bytes per second each way, and what
the service's status advises for EKF2_EV_DELAY / VISO_DELAY_MS.

``--send-delay-ms`` sets ``mavlink.send_delay_ms`` (the constant-latency hold), one number
or per profile; ``--ev-delay-ms`` the autopilot's EKF2_EV_DELAY / VISO_DELAY_MS, one number
or per ``profile/flavour`` (unset: the autopilot's default, 0 / 10). ``--reboot-at T``
reboots the autopilot at T in every flight: the first estimate on the new clock (s after
the reboot) and the worst error in the 5 s after it. ``--camera-offset S``: every flight's
camera PTS is the vehicle clock + S, with ``video.timestamps`` = ``--camera-timestamps`` and
``video.latency_ms`` = ``--camera-latency-ms``. ``--tune`` flies each row again with the
delay the first flight's status advised.

PX4 converges only after 500 TIMESYNC samples with a round trip under 10 ms (50 s at
10 Hz): fly ``--duration 75`` to see it on loopback; on wifi and radio it never converges
and stamps on arrival.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import numpy as np


def _true_offset_us(vehicle: dict) -> float:
    """Vehicle clock - CLOCK_MONOTONIC (the service's clock), from the vehicle's own report."""
    c = vehicle["clock"]
    return -c["boot_monotonic_s"] * 1e6 + c["offset_us"]


def _per_key(text: str | None, name: str) -> dict:
    """``"120"`` -> {"": 120.0}; ``"wifi=120,radio/px4=80"`` -> {"wifi": 120.0, "radio/px4": 80.0}."""
    if not text:
        return {}
    out = {}
    for part in text.split(","):
        key, _, val = part.rpartition("=")
        try:
            out[key.strip()] = float(val)
        except ValueError:
            raise SystemExit(f"{name}: {part!r}: expected MS or KEY=MS (KEY a profile or profile/flavour)") from None
    return out


def _lookup(table: dict, profile: str, flavour: str) -> float | None:
    for key in (f"{profile}/{flavour}", profile, ""):
        if key in table:
            return table[key]
    return None


def run_one(profile: str, flavour: str, duration: float, seed: int, reboot_at: float | None = None,
            camera_offset: float | None = None, camera_timestamps: str | None = None,
            camera_latency_ms: float | None = None, ev_delay_ms: float | None = None,
            send_delay_ms: float | None = None) -> dict:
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
    overrides: dict[str, Any] = {}
    if ev_delay_ms is not None:
        vargs += ["--ev-delay-ms", f"{ev_delay_ms:.1f}"]
    if send_delay_ms:
        overrides["mavlink.send_delay_ms"] = float(send_delay_ms)
    if camera_offset is not None:
        vargs += ["--camera-pts-offset", str(camera_offset)]
        if camera_timestamps:
            overrides["video.timestamps"] = camera_timestamps
        if camera_latency_ms is not None:
            overrides["video.latency_ms"] = float(camera_latency_ms)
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
    sm = r["service"].get("mavlink") or {}
    adv = sm.get("time_advice") or {}
    tr = r.get("trace") or {}
    dt = np.asarray(tr.get("time_error_ms") or [np.nan], dtype=float)
    terr = np.abs(dt)
    hold = sm.get("hold") or {}
    n_hold = (hold.get("held") or 0) + (hold.get("late") or 0)
    return dict(profile=profile, flavour=flavour, estimates=v.get("estimates", 0), frames=v["frames_sent"],
                rmse=ap.get("position_rmse_m"), rmse_sender=v.get("position_rmse_m"),
                wrong=ap.get("wrong_time"), future=ap.get("from_the_future"), within3=ap.get("within_3sigma"),
                missed=sm.get("tx_missed_slot"), time_sigma95=sm.get("time_sigma_ms_p95"),
                jitter=sm.get("one_way_jitter_ms"),
                terr50=ap.get("time_error_ms_p50"), terr95=ap.get("time_error_ms_p95"),
                terrmax=float(np.nanmax(terr)), dt5=float(np.nanpercentile(dt, 5)), dt50=float(np.nanmedian(dt)),
                dt95=float(np.nanpercentile(dt, 95)),
                lat50=ap.get("latency_ms_p50"), e2e50=v.get("latency_ms_p50"),
                ts_conv=conv, off_err_ms=off_err_ms, rtt50=rtt[0], rtt95=rtt[1],
                ap_conv=ap.get("converged_at_s"), ap_samples=ap.get("timesync_samples"),
                up_bps=(mav.get("up") or {}).get("bytes_per_s_in"), down_bps=(mav.get("down") or {}).get("bytes_per_s_in"),
                queue_drops=(mav.get("up") or {}).get("dropped_queue"),
                reboot_first=reb and reb.get("first_estimate_s"), reboot_max=reb and reb.get("max_error_5s_m"),
                state=r["service"].get("state"), ev_delay=ap.get("ev_delay_ms"),
                after_conv=ap.get("after_convergence"), send_delay=send_delay_ms or 0.0,
                queued50=sm.get("queued_age_ms_p50"), queued95=sm.get("queued_age_ms_p95"),
                late_share=(hold.get("late") or 0) / n_hold if n_hold else None,
                release95=sm.get("hold_release_ms_p95"),
                adv_px4=adv.get("ekf2_ev_delay_ms"), adv_ap=adv.get("viso_delay_ms"), advice=adv.get("note"))


def _f(x, fmt):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--profiles", default="none,wifi,radio,lossy")
    ap.add_argument("--flavours", default="px4,ardupilot")
    ap.add_argument("--send-delay-ms", default=None, help="mavlink.send_delay_ms: MS or PROFILE[/FLAVOUR]=MS,...")
    ap.add_argument("--ev-delay-ms", default=None, help="EKF2_EV_DELAY / VISO_DELAY_MS: MS or PROFILE[/FLAVOUR]=MS,...")
    ap.add_argument("--reboot-at", type=float, default=None, help="reboot the autopilot at this flight time")
    ap.add_argument("--camera-offset", type=float, default=None, help="camera PTS = vehicle clock + S")
    ap.add_argument("--camera-timestamps", default=None, help="video.timestamps with --camera-offset")
    ap.add_argument("--camera-latency-ms", type=float, default=None, help="video.latency_ms with --camera-offset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tune", action="store_true",
                    help="fly each row again with the EKF2_EV_DELAY / VISO_DELAY_MS its status advised (at most 250 "
                         "for ArduPilot)")
    args = ap.parse_args(argv)
    send = _per_key(args.send_delay_ms, "--send-delay-ms")
    evd = _per_key(args.ev_delay_ms, "--ev-delay-ms")
    common: dict[str, Any] = dict(reboot_at=args.reboot_at, camera_offset=args.camera_offset,
                  camera_timestamps=args.camera_timestamps, camera_latency_ms=args.camera_latency_ms)
    rows = []
    for p in args.profiles.split(","):
        for fl in args.flavours.split(","):
            kw: dict[str, Any] = dict(common, send_delay_ms=_lookup(send, p, fl), ev_delay_ms=_lookup(evd, p, fl))
            print(f"flying {args.duration:.0f} s: {p} / {fl} (send delay {kw['send_delay_ms'] or 0:.0f} ms, "
                  f"EV delay {_f(kw['ev_delay_ms'], '{:.0f}')} ms) ...", file=sys.stderr)
            try:
                row = run_one(p, fl, args.duration, args.seed, **kw)
            except (RuntimeError, ValueError, OSError) as exc:
                row = dict(profile=p, flavour=fl, error=str(exc).splitlines()[0][:80])
            rows.append(row)
            if args.tune and "error" not in row:
                ev = row["adv_px4"] if fl == "px4" else row["adv_ap"]
                if ev is None:
                    continue
                ev = min(250.0, ev) if fl == "ardupilot" else ev
                kw["ev_delay_ms"] = round(ev)
                print(f"flying {args.duration:.0f} s: {p} / {fl}, EV delay {ev:.0f} ms ...", file=sys.stderr)
                try:
                    rows.append(run_one(p, fl, args.duration, args.seed, **kw))
                except (RuntimeError, ValueError, OSError) as exc:
                    rows.append(dict(profile=p, flavour=fl, error=str(exc).splitlines()[0][:80]))
    extra = "".join([f", reboot at {args.reboot_at:.0f} s" if args.reboot_at is not None else "",
                     f", camera PTS +{args.camera_offset:.0f} s ({args.camera_timestamps})"
                     if args.camera_offset is not None else ""])
    print(f"\nlink benchmark, SLS, {args.duration:.0f} s per flight{extra}; errors and times as the autopilot "
          "fuses them\n")
    hdr = (f"{'link':>6} {'flavour':>9} {'D ms':>4} {'EV ms':>5} {'est.':>5} {'RMSE cm':>7} {'(usec)':>6} "
           f"{'wrong t':>7} {'3sig':>4} {'sig_t':>5} {'missed':>6} {'dt p5/50/95 ms':>17} {'|dt| max':>8} {'lat p50':>7} {'queued p50/95':>13} {'late':>5} "
           f"{'advised EV px4/ap':>17} {'RTT p50 ms':>10} {'AP conv s / n':>13} {'tlm B/s up/down':>15} "
           f"{'reboot 1st s / max m':>20}")
    print(hdr)
    for r in rows:
        if "error" in r:
            print(f"{r['profile']:>6} {r['flavour']:>9}  error: {r['error']}")
            continue
        print(f"{r['profile']:>6} {r['flavour']:>9} {r['send_delay']:4.0f} {_f(r['ev_delay'], '{:5.0f}')} "
              f"{r['estimates']:5d} {_f(r['rmse'] and r['rmse'] * 100, '{:7.2f}')} "
              f"{_f(r['rmse_sender'] and r['rmse_sender'] * 100, '{:6.2f}')} {_f(r['wrong'], '{:7d}')} "
              f"{_f(r['within3'] and r['within3'] * 100, '{:3.0f}%')} {_f(r['time_sigma95'], '{:5.1f}')} "
              f"{_f(r['missed'], '{:6d}')} "
              f"{_f(r['dt5'], '{:5.0f}')}/{_f(r['dt50'], '{:5.0f}')}/{_f(r['dt95'], '{:<5.0f}')} "
              f"{_f(r['terrmax'], '{:8.0f}')} {_f(r['lat50'], '{:7.1f}')} "
              f"{_f(r['queued50'], '{:6.1f}')}/{_f(r['queued95'], '{:<6.1f}')} "
              f"{_f(r['late_share'] and r['late_share'] * 100, '{:4.0f}%')} "
              f"{_f(r['adv_px4'], '{:8.0f}')}/{_f(r['adv_ap'], '{:<8.0f}')} {_f(r['rtt50'], '{:10.1f}')} "
              f"{_f(r['ap_conv'], '{:7.1f}')} / {_f(r['ap_samples'], '{:<3d}')} "
              f"{_f(r['up_bps'], '{:7.0f}')}/{_f(r['down_bps'], '{:<7.0f}')} "
              f"{_f(r['reboot_first'], '{:9.2f}')} / {_f(r['reboot_max'], '{:<8.3f}')}")
    for r in rows:
        a = r.get("after_conv")
        if a:
            print(f"{r['profile']} / {r['flavour']} after PX4's timesync converged: {a['estimates']} estimates, "
                  f"{a['wrong_time']} at a wrong time, RMSE {a['position_rmse_m'] * 100:.2f} cm, "
                  f"|dt| p95 {a['time_error_ms_p95']:.1f} ms")
        if r.get("release95") is not None:
            print(f"{r['profile']} / {r['flavour']} held estimates left {r['release95']:.1f} ms after their due "
                  "time (p95)")
        if r.get("advice"):
            print(f"{r['profile']} / {r['flavour']} status advice: {r['advice']}")
    print("\nD: mavlink.send_delay_ms; EV: EKF2_EV_DELAY (px4) / VISO_DELAY_MS (ardupilot); RMSE cm: at the "
          "autopilot's fusion time (usec: at the sender's own time of validity); wrong t: fusion time > 20 ms off "
          "the capture time or from the future; 3sig: error at the fusion time within the sent 3 sigma; sig_t: "
          "the time sigma folded into the sent covariance (p95, ms); missed: held estimates too late for their "
          "slot to an autopilot that stamps on arrival, not sent; dt: fusion time - capture time (percentiles, signed); lat: arrival - fusion time; "
          "queued: capture -> handed to the link (the pipeline); late: share of estimates the pipeline gave later "
          "than D; advised EV: the service's status (mavlink.time_advice); AP conv / n: PX4's own filter converged "
          "(s after the flight start) / the TIMESYNC samples it used (500 to converge)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

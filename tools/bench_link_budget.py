"""TagNav's own error over the wifi link profile, one impairment at a time.

    python tools/bench_link_budget.py [--duration 15] [--runs 3] [--first-seed 1] [--scenario sls]
                                      [--variants loopback,wifi,loss0,jitter0,delay0,camera-loopback,
                                                  loss-only,camera-only,video-clean,telemetry-clean]

Flies the same scenario (``tagnav demo``'s flight: the service in this process, the fake
vehicle in its own) on loopback and through the ``wifi`` profile of
``link/fakevehicle/netem.py`` (30 +/- 8 ms each way, 1 % loss, both links; its camera sends a
key frame every 1/3 s at 2000 kbit/s), and through variants of it with one impairment
removed or kept alone:

- ``loss0`` / ``jitter0`` / ``delay0``: that field set to 0 on every link of the profile
  (``delay0`` keeps the 8 ms jitter, clipped at 0);
- ``camera-loopback``: the camera's loopback settings (one key frame a second, 4 Mbit/s);
- ``loss-only`` (no delay, no jitter), ``camera-only`` (no delay, jitter nor loss: only the
  camera's settings);
- ``video-clean`` (the video link ideal, MAVLink as wifi), ``telemetry-clean`` (MAVLink ideal).

Each variant flies ``--runs`` times (seeds ``--first-seed`` on, 1 by default; the variants in
turn, so that a change of the machine's load reaches all of them). Per flight, every estimate
the autopilot side received is compared with the truth at its own time of validity (``usec``),
horizontally (north, east) and vertically; an estimate is a *frame* estimate when its ``usec`` is the
capture time of a frame the core processed, else a *forecast* (the service's coast between
frames, ``gcs/service.py`` ``_coast_if_video_gap``). The table gives the mean and the spread
(min-max) over the runs of the horizontal RMSE, the RMSE of frame estimates and of forecasts,
the share of the squared error the forecasts carry, the share of the frames sent that the
service decoded and the within-3-sigma share.

The variants reach the fake vehicle's process through a ``sitecustomize`` module written to a
temporary folder on its ``PYTHONPATH``, which replaces the ``wifi`` entry of
``link.fakevehicle.netem.PROFILES`` there (and in this process) before anything runs.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

VARIANT_ENV = "TAGNAV_BENCH_WIFI_VARIANT"

# name -> (link profile or None, changes to the wifi profile: per-link model fields, camera fields)
VARIANTS: dict[str, tuple[str | None, dict[str, Any]]] = {
    "loopback": (None, {}),
    "wifi": ("wifi", {}),
    "loss0": ("wifi", {"all": {"loss": 0.0}}),
    "jitter0": ("wifi", {"all": {"jitter_ms": 0.0}}),
    "delay0": ("wifi", {"all": {"delay_ms": 0.0}}),
    "camera-loopback": ("wifi", {"camera_keyframe_s": None, "camera_bitrate_kbit_s": None}),
    "loss-only": ("wifi", {"all": {"delay_ms": 0.0, "jitter_ms": 0.0}}),
    "camera-only": ("wifi", {"all": {"delay_ms": 0.0, "jitter_ms": 0.0, "loss": 0.0}}),
    "video-clean": ("wifi", {"video_up": {"delay_ms": 0.0, "jitter_ms": 0.0, "loss": 0.0}}),
    "telemetry-clean": ("wifi", {"mavlink_up": {"delay_ms": 0.0, "jitter_ms": 0.0, "loss": 0.0},
                                 "mavlink_down": {"delay_ms": 0.0, "jitter_ms": 0.0, "loss": 0.0}}),
}

_SITECUSTOMIZE = f'''"""Written by tools/bench_link_budget.py: a variant of the wifi link profile."""
import json
import os

_spec = os.environ.get("{VARIANT_ENV}")
if _spec:
    import sys
    sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
    from bench_link_budget import apply_variant
    apply_variant(json.loads(_spec))
'''


def apply_variant(spec: dict[str, Any]) -> None:
    """Replace ``PROFILES["wifi"]`` by the wifi profile with ``spec``'s changes."""
    from dataclasses import replace

    from link.fakevehicle import netem

    p = netem.PROFILES["wifi"]
    kw: dict[str, Any] = {}
    for link in ("mavlink_up", "mavlink_down", "video_up"):
        kw[link] = replace(getattr(p, link), **{**spec.get("all", {}), **spec.get(link, {})})
    for key in ("camera_keyframe_s", "camera_bitrate_kbit_s"):
        if key in spec:
            kw[key] = spec[key]
    netem.PROFILES["wifi"] = replace(p, **kw)


def fly_variant(name: str, seed: int, duration: float, scenario: str, site: Path) -> dict[str, Any]:
    """One flight of variant ``name``; the per-estimate errors split into frame estimates and forecasts."""
    from gcs.demo import fly, frame_capture_times
    from link.fakevehicle import netem

    link, spec = VARIANTS[name]
    original = netem.PROFILES["wifi"]
    env_before = {k: os.environ.get(k) for k in (VARIANT_ENV, "PYTHONPATH")}
    frame_times, monitor = frame_capture_times()
    try:
        if spec:
            os.environ[VARIANT_ENV] = json.dumps(spec)
            os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env_before["PYTHONPATH"]) if p)
            apply_variant(spec)
        r = fly(scenario, duration=duration, seed=seed, log=lambda *_: None, link=link, monitor=monitor)
    finally:
        netem.PROFILES["wifi"] = original
        for k, v in env_before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    tr, v, vid = r["trace"], r["vehicle"], r["service"].get("video") or {}
    est, truth, sig = (np.asarray(tr[k], dtype=float).reshape(-1, 3) for k in ("est", "truth", "sigma"))
    err = est - truth
    h2 = err[:, 0] ** 2 + err[:, 1] ** 2
    is_frame = np.array([int(u) in frame_times for u in tr["usec"]], dtype=bool)

    def rms(mask: np.ndarray) -> float:
        return float(np.sqrt(np.mean(h2[mask]))) if mask.any() else math.nan

    return dict(n=len(err), h_rmse=rms(np.ones(len(err), bool)), h_max=float(np.sqrt(h2.max())) if len(err) else math.nan,
                v_rmse=float(np.sqrt(np.mean(err[:, 2] ** 2))) if len(err) else math.nan,
                frame_rmse=rms(is_frame), forecast_rmse=rms(~is_frame), forecasts=int((~is_frame).sum()),
                forecast_sse=float(h2[~is_frame].sum() / h2.sum()) if len(err) and h2.sum() > 0 else math.nan,
                within3=float(np.mean(np.all(np.abs(err) <= 3 * sig, axis=1))) if len(err) else math.nan,
                decoded=vid.get("decoded", 0) / max(1, v.get("frames_sent", 0)),
                corrupt=vid.get("corrupt", 0), skipped=vid.get("skipped", 0),
                video_lost=(((v.get("link") or {}).get("video") or {}).get("up") or {}).get("lost", 0),
                mavlink_lost=sum((((v.get("link") or {}).get("mavlink") or {}).get(d) or {}).get("lost", 0)
                                 for d in ("up", "down")))


def _stat(rows: list[dict], key: str, scale: float = 1.0, fmt: str = "{:.1f}") -> str:
    xs = [r[key] * scale for r in rows if not math.isnan(r[key])]
    if not xs:
        return "-"
    if len(xs) == 1:
        return fmt.format(xs[0])
    return f"{fmt.format(np.mean(xs))} ({fmt.format(min(xs))}-{fmt.format(max(xs))})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1, help="the runs fly seeds first-seed .. first-seed + runs - 1")
    ap.add_argument("--scenario", default="sls")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", default=None, help="also write every flight's numbers here")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {', '.join(unknown)}; expected some of {', '.join(VARIANTS)}")
    results: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory(prefix="tagnav-link-budget-") as tmp:
        site = Path(tmp)
        (site / "sitecustomize.py").write_text(_SITECUSTOMIZE)
        for seed in range(args.first_seed, args.first_seed + args.runs):   # the variants in turn
            for n in names:
                print(f"flying {args.scenario} {args.duration:.0f} s: {n}, seed {seed} ...", file=sys.stderr)
                try:
                    results[n].append(fly_variant(n, seed, args.duration, args.scenario, site))
                except (RuntimeError, ValueError, OSError) as exc:
                    print(f"  {n} seed {seed}: {str(exc).splitlines()[0][:100]}", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    print(f"\nTagNav's own error, {args.scenario}, {args.duration:.0f} s a flight, {args.runs} flights a row: "
          "mean (min-max)\n")
    print("| variant | estimates | horizontal RMSE mm | max mm | frame estimates mm | forecasts mm | forecasts "
          "(share of squared error) | frames decoded | within 3 sigma | datagrams lost, video / MAVLink |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        rows = results[n]
        if not rows:
            print(f"| {n} | no flight | | | | | | | | |")
            continue
        share = [r["forecasts"] / r["n"] for r in rows if r["n"]]
        print(f"| {n} | {_stat(rows, 'n', fmt='{:.0f}')} | {_stat(rows, 'h_rmse', 1e3)} | {_stat(rows, 'h_max', 1e3)} | "
              f"{_stat(rows, 'frame_rmse', 1e3)} | {_stat(rows, 'forecast_rmse', 1e3)} | "
              f"{np.mean(share) * 100:.0f} % ({_stat(rows, 'forecast_sse', 100, '{:.0f}')} %) | "
              f"{_stat(rows, 'decoded', 100, '{:.0f}')} % | {_stat(rows, 'within3', 100, '{:.0f}')} % | "
              f"{_stat(rows, 'video_lost', fmt='{:.0f}')} / {_stat(rows, 'mavlink_lost', fmt='{:.0f}')} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Detection time and corner accuracy on rendered frames, OpenCV vs AprilTag 3.

    python tools/bench_detect.py [--frames 40] [--threads 1]
    python tools/bench_detect.py --real [--repeat 5]
    python tools/bench_detect.py --realism [--frames 90]

``--real``: on the real photos of tests/data/real (tests/data/SOURCES), recall of each
backend against AprilTag 3 at full resolution with refine_edges (the reference: every tag
it finds counts as present), ids it reports that the reference does not (wrong ids), and
the median time per photo.

``--realism``: a 30 fps flight past the 10-tag wall (sideways at up to 2.5 m/s, 1.0-3.4 m
from it, yaw swinging at up to 50 deg/s), rendered with each camera effect alone (rolling shutter
of 25 ms readout, 2 and 8 ms exposures, a gain curve 0.45-2.4) and all together (4 ms exposure;
link.fakevehicle.render.Renderer.render_at), the H.264 ones through the fake
camera's encoder at 1, 2 and 4 Mbit/s (average and VBV cap) and decoded back: recall (tags
found with their id / tags whose four corners are in the image), wrong ids, and the corner
error RMS (px) against the exact projection at the frame's time (the centre of its exposure,
the time the filter is told), for 1280x720 and 856x480 and both backends.

Median / p95 time per frame (ms) and median / p95 corner error (px, vs the exact projection
of P_n) for 856x480 and 1280x720 frames with 1, 3 and 10 tags, both backends in one run.
Also the render time per frame (the fake vehicle needs >= 60 fps at 856x480).
"""
from __future__ import annotations

import argparse
import time
from typing import Any

import cv2
import numpy as np

from estimator.timebase import s_to_ticks

from estimator.camera import Camera
from estimator.detect import Detector
from estimator.lie import make_transform
from link.fakevehicle.render import Renderer

R_IT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])   # wall y = 0, tags facing -y


def scene(n_tags: int, size: float = 0.16):
    cols = min(n_tags, 5)
    return [(k, size, make_transform(R_IT, np.array([0.4 * (k % cols - (cols - 1) / 2), 0.0, 1.5 + 0.4 * (k // cols)])))
            for k in range(n_tags)]


def views(n: int, n_tags: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    centre = np.array([0.0, 0.0, 1.5 + 0.2 * (n_tags > 5)])
    for _ in range(n):
        d = rng.uniform(1.0 if n_tags > 3 else 0.7, 3.5)
        ang = np.deg2rad(rng.uniform(0, 45))
        az = rng.uniform(0, 2 * np.pi)
        dirn = np.cos(ang) * np.array([0, -1.0, 0]) + np.sin(ang) * np.array([np.cos(az), 0, np.sin(az)])
        pos = centre + d * dirn
        z = centre - pos
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R_ic = np.column_stack([x, np.cross(z, x), z])
        yield make_transform(R_ic.T, -R_ic.T @ pos)


REAL_DIR = __import__("pathlib").Path(__file__).resolve().parents[1] / "tests" / "data" / "real"


def real_photos():
    """(name, gray image) of every photo in tests/data/real."""
    return [(p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in sorted(REAL_DIR.glob("*.png"))]


def bench_real(threads: int = 1, repeat: int = 5, family: str = "tag36h11") -> dict:
    """Recall / wrong ids / time per backend on the real photos; prints the table, returns it."""
    photos = real_photos()
    backends = {"opencv (default)": Detector(family=family)}
    try:
        backends["apriltag3"] = Detector(family=family, backend="apriltag3", nthreads=threads)
        backends["apriltag3 dec2"] = Detector(family=family, backend="apriltag3", nthreads=threads, quad_decimate=2.0)
    except ImportError:
        print("pupil-apriltags not installed: no reference, nothing to compare")
        return {}
    ref = {name: {d.tag_id for d in backends["apriltag3"].detect(img)} for name, img in photos}
    n_ref = sum(len(v) for v in ref.values())
    rows: dict[str, dict[str, Any]] = {}
    print(f"{len(photos)} photos, {n_ref} tags found by the reference (apriltag3, decimate 1, refine_edges)")
    print(f"{'backend':>18} {'recall':>8} {'found':>7} {'wrong ids':>9} {'t med ms':>9} {'t total ms':>10} {'vs at3':>7}")
    for bname, det in backends.items():
        found = wrong = 0
        per_photo_ms = []
        misses = []
        for name, img in photos:
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                ids = {d.tag_id for d in det.detect(img)}
                times.append(time.perf_counter() - t0)
            per_photo_ms.append(1e3 * min(times))
            found += len(ids & ref[name])
            wrong += len(ids - ref[name])
            if ref[name] - ids:
                misses.append(f"{name}: {sorted(ref[name] - ids)}")
        rows[bname] = dict(recall=found / max(n_ref, 1), found=found, wrong=wrong,
                           t_med_ms=float(np.median(per_photo_ms)), t_total_ms=float(np.sum(per_photo_ms)), misses=misses)
    t_ref = rows["apriltag3"]["t_total_ms"]
    for bname, r in rows.items():
        print(f"{bname:>18} {100 * r['recall']:>7.1f}% {r['found']:>3}/{n_ref:<3} {r['wrong']:>9} {r['t_med_ms']:>9.2f} "
              f"{r['t_total_ms']:>10.1f} {r['t_total_ms'] / t_ref:>6.2f}x")
    for bname, r in rows.items():
        for m in r["misses"]:
            print(f"  {bname} misses {m}")
    return rows


# ---------------------------------------------------------------- --realism
READOUT_S = 0.025      # rolling shutter: 25 ms from the first row to the last (a 30 fps CMOS sensor)
SUBFRAMES = 8          # sub-exposures averaged for motion blur
GAIN_CURVE = ((0.0, 1.0), (0.6, 2.4), (1.5, 0.45), (2.4, 1.6), (3.0, 1.0))   # auto-exposure hunting, 3 s
#: effect -> (rolling shutter, exposure s, gain curve)
EFFECTS = {"sharp": (False, 0.0, False), "rolling 25ms": (True, 0.0, False), "blur 2ms": (False, 0.002, False),
           "blur 8ms": (False, 0.008, False), "gain 0.45-2.4": (False, 0.0, True), "all, 4ms": (True, 0.004, True)}


def flight_pose(s: float) -> np.ndarray:
    """T_ci of the benchmark flight at time s: map -> camera, camera looking at the wall (+y)."""
    x = 1.2 * np.sin(2 * np.pi * s / 3.0)                  # 2.5 m/s peak sideways
    d = 2.2 + 1.2 * np.sin(2 * np.pi * s / 7.0 + 1.0)      # 1.0 .. 3.4 m from the wall
    z = 1.7 + 0.2 * np.sin(2 * np.pi * s / 4.0)
    yaw = np.deg2rad(20.0) * np.sin(2 * np.pi * s / 2.5)   # up to 50 deg/s
    pos = np.array([x, -d, z])
    fwd = np.array([np.sin(yaw), np.cos(yaw), 0.0])
    right = np.cross(fwd, [0, 0, 1.0])
    R_ic = np.column_stack([right, np.cross(fwd, right), fwd])
    return make_transform(R_ic.T, -R_ic.T @ pos)


def gain_at(s: float) -> float:
    ts, gs = zip(*GAIN_CURVE)
    return float(np.interp(s % GAIN_CURVE[-1][0], ts, gs))


def render_effect(rend: Renderer, effect: str, s: float) -> np.ndarray:
    rolling, exposure, gain = EFFECTS[effect]
    rows = rend.camera.height
    if rows is None:
        raise ValueError("render_effect: the camera needs its image size")
    return rend.render_at(flight_pose, s, line_time_s=READOUT_S / (rows - 1) if rolling else 0.0,
                          exposure_s=exposure, subframes=SUBFRAMES if exposure else 1,
                          gain=gain_at(s) if gain else 1.0)


def h264_round_trip(frames, fps: float, kbit: float) -> tuple[list, float]:
    """Frames through the fake camera's encoder settings at ``kbit`` and back; the measured kbit/s."""
    from fractions import Fraction

    import av
    from av.video.codeccontext import VideoCodecContext

    from link.fakevehicle.streamer import encoder_options, pick_h264_encoder

    name = pick_h264_encoder()
    bit_rate, opts = encoder_options(name, bitrate_kbit_s=kbit)
    enc = av.CodecContext.create(name, "w")
    if not isinstance(enc, VideoCodecContext):
        raise ValueError(f"encoder {name!r} is not a video encoder")
    h, w = frames[0].shape
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.time_base, enc.framerate = Fraction(1, 90_000), Fraction(fps).limit_denominator(1001)
    enc.bit_rate, enc.gop_size, enc.max_b_frames, enc.options = bit_rate, int(round(fps)), 0, opts
    dec = av.CodecContext.create("h264", "r")
    out, nbytes = [], 0

    def take(packets):
        nonlocal nbytes
        for p in packets:
            nbytes += p.size
            for f in dec.decode(p):
                out.append(f.to_ndarray(format="gray"))

    for k, img in enumerate(frames):
        fr = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
        fr.pts = s_to_ticks(k / fps)
        take(enc.encode(fr))
    take(enc.encode(None))
    for f in dec.decode(None):
        out.append(f.to_ndarray(format="gray"))
    return out, nbytes * 8 / (len(frames) / fps) / 1e3


def score(det, frames, truths, scene_ids) -> dict:
    """Recall over the tags wholly in the image; wrong = ids not in the scene at all (a tag
    cut by the image border may be found, and counts neither way)."""
    found = total = wrong = 0
    sq = []
    for img, truth in zip(frames, truths):
        total += len(truth)
        for d in det.detect(img):
            if d.tag_id in truth:
                found += 1
                sq.extend(np.sum((d.corners - truth[d.tag_id]) ** 2, axis=1))
            elif d.tag_id not in scene_ids:
                wrong += 1
    return dict(recall=found / max(total, 1), wrong=wrong,
                rms=float(np.sqrt(np.mean(sq))) if sq else float("nan"),
                p95=float(np.sqrt(np.percentile(sq, 95))) if sq else float("nan"))


def bench_realism(n_frames: int = 90, threads: int = 1, fps: float = 30.0, bitrates=(1000, 2000, 4000)) -> list:
    """Recall and corner error per effect, resolution, bitrate and backend; prints the table."""
    backends = {"opencv": Detector()}
    try:
        backends["apriltag3"] = Detector(backend="apriltag3", nthreads=threads)
    except ImportError:
        print("pupil-apriltags not installed: AprilTag 3 rows skipped")
    print(f"flight: {n_frames} frames at {fps:g} fps; rolling shutter {1e3 * READOUT_S:g} ms readout, blur "
          f"{SUBFRAMES} sub-exposures, gain curve {GAIN_CURVE}, sensor noise 1.0 (before gain); corner error vs "
          f"the projection at the frame time")
    print(f"{'frame':>9} {'effect':>14} {'video':>8} {'kbit/s':>7} {'backend':>10} {'recall':>7} "
          f"{'wrong':>5} {'rms px':>7} {'p95 px':>7}")
    rows = []
    times = np.arange(n_frames) / fps
    for (w, h) in ((1280, 720), (856, 480)):
        f = 537.29 * w / 856
        cam = Camera(K=np.array([[f, 0, w / 2 - 0.67], [0, f, h / 2 + 0.18], [0, 0, 1]]), width=w, height=h)
        rend = Renderer(cam, scene(10), seed=1, noise_sigma=1.0)
        truths = [{i: c for i, c in rend.project_corners(flight_pose(s)).items() if cam.in_image(c, 4).all()}
                  for s in times]
        for effect in EFFECTS:
            raw = [render_effect(rend, effect, s) for s in times]
            videos: list[tuple[str, float | None, list[np.ndarray]]] = [("raw", None, raw)]
            if effect in ("sharp", "all, 4ms"):
                for kbit in bitrates:
                    dec, measured = h264_round_trip(raw, fps, kbit)
                    videos.append((f"h264 {kbit // 1000}M", measured, dec))
            for video, kbit_s, frames in videos:
                for bname, det in backends.items():
                    r = score(det, frames, truths, {t.tag_id for t in rend.tags})
                    rows.append(dict(frame=f"{w}x{h}", effect=effect, video=video, kbit_s=kbit_s, backend=bname, **r))
                    kb = f"{kbit_s:7.0f}" if kbit_s is not None else f"{'-':>7}"
                    print(f"{w}x{h:<5} {effect:>14} {video:>8} {kb} {bname:>10} {100 * r['recall']:>6.1f}% "
                          f"{r['wrong']:>5} {r['rms']:>7.3f} {r['p95']:>7.3f}", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads for the run")
    ap.add_argument("--real", action="store_true", help="recall and time on the real photos of tests/data/real")
    ap.add_argument("--repeat", type=int, default=5, help="--real: runs per photo (the fastest counts)")
    ap.add_argument("--realism", action="store_true",
                    help="recall and corner error under rolling shutter, motion blur, gain and H.264 bitrates")
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    if args.real:
        bench_real(args.threads, args.repeat)
        return 0
    if args.realism:
        bench_realism(args.frames if args.frames != 40 else 90, args.threads)
        return 0
    backends = {"opencv": Detector()}
    try:
        backends["apriltag3"] = Detector(backend="apriltag3", nthreads=args.threads)
        backends["apriltag3 dec2"] = Detector(backend="apriltag3", nthreads=args.threads, quad_decimate=2.0)
    except ImportError:
        print("pupil-apriltags not installed: AprilTag 3 rows skipped")
    print(f"{'frame':>9} {'tags':>4} {'backend':>14} {'det/frame':>9} {'t med ms':>8} {'t p95 ms':>8} "
          f"{'err med px':>10} {'err p95 px':>10} {'render ms':>9}")
    for (w, h, f) in ((856, 480, 537.29), (1280, 720, 537.29 * 1280 / 856)):
        cam = Camera(K=np.array([[f, 0, w / 2 - 0.67], [0, f, h / 2 + 0.18], [0, 0, 1]]), width=w, height=h)
        for n_tags in (1, 3, 10):
            rend = Renderer(cam, scene(n_tags), seed=1, noise_sigma=1.0)
            frames, render_t = [], []
            for T_ci in views(args.frames, n_tags):
                t0 = time.perf_counter()
                img = rend.render(T_ci)
                render_t.append(time.perf_counter() - t0)
                truth = {i: c for i, c in rend.project_corners(T_ci).items() if cam.in_image(c, 4).all()}
                frames.append((img, truth))
            for name, det in backends.items():
                times, errs, found, total = [], [], 0, 0
                for img, truth in frames:
                    t0 = time.perf_counter()
                    dets = det.detect(img)
                    times.append(time.perf_counter() - t0)
                    total += len(truth)
                    for d in dets:
                        if d.tag_id in truth:
                            found += 1
                            errs.extend(np.linalg.norm(d.corners - truth[d.tag_id], axis=1))
                t_ms = 1e3 * np.array(times)
                e = np.array(errs) if errs else np.array([np.nan])
                print(f"{w}x{h:<5} {n_tags:>4} {name:>14} {found / len(frames):>5.1f}/{total / len(frames):<3.1f} "
                      f"{np.median(t_ms):>8.2f} {np.percentile(t_ms, 95):>8.2f} {np.median(e):>10.3f} "
                      f"{np.percentile(e, 95):>10.3f} {1e3 * np.median(render_t):>9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

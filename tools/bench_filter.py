"""Benchmark of the TIE-EKF, the EKF and the Schmidt filter with each propagation model: predict and update (1 and 3 tags), single and batched.

    python tools/bench_filter.py [--batch 200] [--repeat 2000]

Prints a table of microseconds per call (median of 5 rounds) for every mode and propagation
model (``FilterConfig.propagation``), with the cost per frame (one predict and a 3-tag
update; for "imu" the predict integrates one interval's 200 Hz IMU samples). Targets on a 2-core machine: predict <= 30 us and a 3-tag update <= 200 us single;
200 batched 3-tag updates <= 20x one. Then the live service's case for the joint filters: one
filter on a 24-tag wall with all ``max_tags`` = 8 slots held, predict + 3-tag update, TIE-EKF
against Schmidt with first-order (eps, 6 per tag) and corner (12 per tag) consider states,
for each propagation model.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from estimator import lie
from estimator.camera import load_camera
from estimator.filter import PROPAGATIONS, FilterConfig, TagEKF, measurement_model
from estimator.imu import GRAVITY, ImuSamples
from estimator.tagmap import Tag, TagMap

ROOT = Path(__file__).resolve().parents[1]


def _time(fn, repeat: int) -> float:
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        rounds.append((time.perf_counter() - t0) / repeat)
    return float(np.median(rounds)) * 1e6


def _predictor(f, prop: str, Sw, dt: float = 0.05, imu_rate: float = 200.0):
    """One predict over ``dt``: the twist models' ``predict``, or for "imu" ``predict_imu`` over
    that interval's IMU samples (hover: specific force (0, 0, -g)), the filter anchored first."""
    B = f.batch
    if prop != "imu":
        v, w = np.zeros((B, 3)), np.zeros((B, 3))
        return lambda: f.predict(dt, v, w, Sw)
    n = int(np.ceil(dt * imu_rate)) + 1
    acc = np.broadcast_to([0.0, 0.0, -GRAVITY], (n, B, 3)).copy()
    gyro = np.zeros((n, B, 3))
    clock = {"t": 0.0}
    f.predict_imu(0.0, ImuSamples(np.array([0.0]), acc[:1], gyro[:1]))

    def step():
        t0 = clock["t"]
        clock["t"] = t0 + dt
        f.predict_imu(t0 + dt, ImuSamples(t0 + np.arange(n) / imu_rate, acc, gyro))
    return step


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=2000)
    args = ap.parse_args(argv)
    from estimator.tagmap import load_tagmap

    cam = load_camera(ROOT / "configs" / "cameras" / "bebop2.yaml")
    tm = load_tagmap(ROOT / "configs" / "maps" / "lab3.toml").with_sigma(
        np.diag([0.02, 0.02, 0.0, 0.0, 0.0, np.deg2rad(2.0)]) ** 2, frame="tag")
    T_cv = lie.make_transform(np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]), np.zeros(3))
    T_vi = lie.se3_inverse(lie.make_transform(np.column_stack([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), [0, -2, 1.5]))
    T_it, _, sizes = tm.arrays([0, 1, 2])
    y = measurement_model(T_vi, T_cv, cam, T_it, sizes)[0]
    Sw = np.eye(6) * 1e-4
    rows = []
    ops = ("predict", "update 1 tag", "update 3 tags", "frame")
    for mode in ("tie", "ekf", "schmidt"):
        for prop in PROPAGATIONS:
            res = {}
            for B in (1, args.batch):
                f = TagEKF(cam, tm, T_cv, FilterConfig(mode=mode, gating=True, propagation=prop), batch=B)
                predict = _predictor(f, prop, Sw)
                f.initialize(T_vi, np.eye(6) * 1e-4)
                rep = max(20, args.repeat // (1 if B == 1 else 20))
                res[B, "predict"] = _time(predict, rep)
                res[B, "update 1 tag"] = _time(lambda f=f: f.update([1], y[1:2]), rep)
                res[B, "update 3 tags"] = _time(lambda f=f: f.update([0, 1, 2], y), rep)
                res[B, "frame"] = res[B, "predict"] + res[B, "update 3 tags"]
            for op in ops:
                s, b = res[1, op], res[args.batch, op]
                rows.append((mode, prop, op, s, b, b / s))
    print(f"{'mode':<8} {'propagation':<11} {'operation':<14} {'single us':>10} {f'batch {args.batch} us':>14} "
          f"{'batch/single':>13}")
    for mode, prop, op, s, b, r in rows:
        print(f"{mode:<8} {prop:<11} {op:<14} {s:>10.1f} {b:>14.1f} {r:>13.1f}")
    print("('frame' = predict + update 3 tags: the cost per video frame)")

    # a site-sized map: 24 tags 0.5 m apart on the lab wall, 8 of them held by the joint filters
    t0 = tm[0]
    wall = TagMap(tm.family, {i: Tag(i, t0.size, lie.make_transform(t0.T_it[:3, :3], [-6.0 + 0.5 * i, 0.0, 1.5]))
                              for i in range(24)}, "wall24").with_sigma(
        np.diag([0.02, 0.02, 0.0, 0.0, 0.0, np.deg2rad(2.0)]) ** 2, frame="tag")
    seen = [list(range(k, k + 3)) for k in range(0, 24, 3)]
    view = [11, 12, 13]
    y_view = measurement_model(T_vi, T_cv, cam, *wall.arrays(view)[::2])[0]
    print("\none filter, 24-tag map, 8 tags held: predict + 3-tag update")
    print(f"{'filter':<28} {'propagation':<11} {'state':>6} {'us':>8}")
    variants: tuple[tuple[str, dict[str, Any]], ...] = (
        ("tie", dict(mode="tie")), ("schmidt, consider=pose", dict(mode="schmidt", consider="pose")),
        ("schmidt, consider=corners", dict(mode="schmidt")))
    for (label, kw), prop in ((c, p) for c in variants for p in PROPAGATIONS):
        f = TagEKF(cam, wall, T_cv, FilterConfig(**kw, propagation=prop), batch=1)
        predict = _predictor(f, prop, Sw, dt=1 / 30)
        f.initialize(T_vi, np.eye(6) * 1e-4)
        for ids in seen:                                    # fill the slots
            f.update(ids, measurement_model(T_vi, T_cv, cam, *wall.arrays(ids)[::2])[0])

        def step(f=f, predict=predict):
            predict()
            f.update(view, y_view)
        us = _time(step, max(20, args.repeat // 4))
        print(f"{label:<28} {prop:<11} {f.P_joint.shape[-1]:>6} {us:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

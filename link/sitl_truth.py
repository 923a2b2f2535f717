"""The SITL's truth: where the vehicle really is, on the SITL's clock (s since its boot).

SIM_STATE (libraries/SITL/SITL.cpp ``SIM::sim_state_send``): ``lat_int`` / ``lon_int`` are
the SITL's ``Location`` (libraries/SITL/SIM_Aircraft.cpp ``Aircraft::update_position``:
``location = origin; location.offset(position.x, position.y)``, and ``Location::offset_latlng``
truncates the offset to whole 1e-7 degrees toward zero), ``alt`` is ``home.alt - position.z``
truncated to whole centimetres; so positions come in steps of 1.11 cm north, 1.11 cm x
cos(lat) east and 1 cm down. :class:`TruthTrack` keeps the continuous position inside the step
by integrating SIM_STATE's velocity (continuous), pulled slowly toward the step's centre; in
flight that is still 5-7 mm off in each axis. So the exact truth comes from the SITL's own log
(link/sitl_log.py: SIM2, the position in doubles at 400 Hz, 0.1-0.2 s late), carried forward
to the present on SIM_STATE's velocity; the rebuilt one stands in only where the log has not
come (the first seconds after boot). The attitude is SIM_STATE's quaternion.
"""
from __future__ import annotations

import bisect
import threading

import numpy as np

#: libraries/AP_Math/definitions.h: metres per 1e-7 degree of latitude.
LATLON_TO_M = 0.011131884502145034


def hermite(a, h, p0, v0, p1, v1):
    """The cubic Hermite between (p0, v0) and (p1, v1) a span ``h`` apart, at the fraction ``a``
    of it (arrays broadcast: one time or many): exact for the smooth motion between samples."""
    return ((2 * a**3 - 3 * a**2 + 1) * p0 + (a**3 - 2 * a**2 + a) * h * v0
            + (-2 * a**3 + 3 * a**2) * p1 + (a**3 - a**2) * h * v1)


class TruthTrack:
    """The SITL's true NED position (relative to home) and attitude, on the SITL's clock
    (seconds since its boot): SIM2 where the log has it, SIM_STATE rebuilt elsewhere (module doc)."""

    PULL_S = 1.0   # time constant of the pull toward the reported step's centre
    CARRY_S = 1.0  # the longest the exact truth (SIM2) is carried forward on SIM_STATE's velocity

    def __init__(self, home):
        """``home``: link/sitl.py ``Home`` (its lat_e7, lon_e7, lon_scale, alt_m)."""
        self.home = home
        self.step = np.array([LATLON_TO_M, LATLON_TO_M * home.lon_scale, 0.01])
        self.t: list[float] = []
        self.p: list[np.ndarray] = []
        self.v: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self._est: np.ndarray | None = None
        self._lock = threading.Lock()
        # the exact truth from the SITL's log (link/sitl_log.py), when it comes
        self.xt: list[float] = []
        self.xp: list[tuple] = []
        self.xv: list[tuple] = []
        self.rebuilt_error: dict | None = None   # what the rebuilt truth was off by (finalise)

    def _interval(self, lat_int: int, lon_int: int, alt_m: float) -> tuple[np.ndarray, np.ndarray]:
        """[lo, hi] of the NED position that SITL reports as these: north and east offsets
        truncated toward zero (``Location::offset_latlng``), the altitude in cm truncated
        (``static_cast<int32_t>(home.alt - position.z * 100)``, positive: rounded down)."""
        k = np.array([lat_int - self.home.lat_e7, lon_int - self.home.lon_e7], dtype=float)
        lo = np.where(k > 0, k, np.where(k < 0, k - 1, -1.0)) * self.step[:2]
        hi = np.where(k > 0, k + 1, np.where(k < 0, k, 1.0)) * self.step[:2]
        up_cm = int(round(alt_m * 100.0)) - int(round(self.home.alt_m * 100.0))
        return np.array([lo[0], lo[1], -(up_cm + 1) * 0.01]), np.array([hi[0], hi[1], -up_cm * 0.01])

    def add(self, t: float, m) -> None:
        lo, hi = self._interval(int(m.lat_int), int(m.lon_int), float(m.alt))
        v = np.array([m.vn, m.ve, m.vd], dtype=float)
        q = np.array([m.q1, m.q2, m.q3, m.q4], dtype=float)
        with self._lock:
            if self._est is None or not self.t:
                est = 0.5 * (lo + hi)
            else:
                dt = max(0.0, t - self.t[-1])
                est = self._est + 0.5 * (v + self.v[-1]) * dt
                centre = 0.5 * (lo + hi)
                est += (centre - est) * min(1.0, dt / self.PULL_S)
                est = np.clip(est, lo, hi)
            if self.t and t <= self.t[-1]:
                return
            self._est = est
            self.t.append(t)
            self.p.append(est)
            self.v.append(v)
            self.q.append(q / np.linalg.norm(q))

    def add_exact(self, t: float, p, v) -> None:
        """The SITL's exact state at SITL time ``t`` (SIM2: NED position from home, velocity)."""
        with self._lock:
            if self.xt and t <= self.xt[-1]:
                return
            self.xt.append(float(t))
            self.xp.append(tuple(float(x) for x in p))
            self.xv.append(tuple(float(x) for x in v))

    def exact_until(self) -> float | None:
        with self._lock:
            return self.xt[-1] if self.xt else None

    def _exact_at(self, t: float):
        """(p, v) from the exact samples at t, carried forward from the last one on SIM_STATE's
        velocity for up to CARRY_S; None outside them. Call with the lock held."""
        xt = self.xt
        if not xt or t < xt[0]:
            return None
        if t <= xt[-1]:
            if len(xt) == 1:
                return np.array(self.xp[0]), np.array(self.xv[0])
            i = min(bisect.bisect_right(xt, t) - 1, len(xt) - 2)
            h = xt[i + 1] - xt[i]
            a = (t - xt[i]) / h if h > 0 else 0.0
            p0, p1 = np.array(self.xp[i]), np.array(self.xp[i + 1])
            v0, v1 = np.array(self.xv[i]), np.array(self.xv[i + 1])
            return hermite(a, h, p0, v0, p1, v1), (1 - a) * v0 + a * v1
        if t - xt[-1] > self.CARRY_S or not self.t:
            return None
        return np.array(self.xp[-1]) + self._integral_v(xt[-1], t, np.array(self.xv[-1])), self._v_at(t)

    def _v_at(self, t: float) -> np.ndarray:
        """SIM_STATE's velocity at t, linear between samples, the last one beyond them."""
        ts = self.t
        if t >= ts[-1]:
            return self.v[-1]
        if t <= ts[0]:
            return self.v[0]
        i = bisect.bisect_right(ts, t) - 1
        a = (t - ts[i]) / (ts[i + 1] - ts[i])
        return (1 - a) * self.v[i] + a * self.v[i + 1]

    def _integral_v(self, a: float, b: float, v_a: np.ndarray) -> np.ndarray:
        """The integral of the velocity from a to b: SIM_STATE's, linear between its samples,
        starting from ``v_a`` (the exact one at a)."""
        knots = [a] + [x for x in self.t[bisect.bisect_right(self.t, a):] if x < b] + [b]
        vs = [v_a] + [self._v_at(x) for x in knots[1:]]
        out = np.zeros(3)
        for k in range(len(knots) - 1):
            out += 0.5 * (vs[k] + vs[k + 1]) * (knots[k + 1] - knots[k])
        return out

    def finalise(self) -> None:
        """After the flight: every SIM_STATE sample inside the exact truth takes the exact
        position and velocity (the report reads these), and ``rebuilt_error`` records what the
        truth rebuilt from SIM_STATE was off by there (mm: RMSE north, east, down)."""
        with self._lock:
            if len(self.xt) < 2:
                return
            err, n = [], 0
            for i, t in enumerate(self.t):
                if self.xt[0] <= t <= self.xt[-1]:
                    p, v = self._exact_at(t)
                    err.append(self.p[i] - p)
                    self.p[i], self.v[i] = p, v
                    n += 1
            if err:
                e = np.array(err)
                self.rebuilt_error = dict(samples=n, rmse_mm=[1000 * float(np.sqrt(np.mean(e[:, k] ** 2)))
                                                              for k in range(3)])

    def latest_t(self) -> float | None:
        with self._lock:
            return self.t[-1] if self.t else None

    def at(self, t: float, max_extrapolate_s: float = 0.1):
        """(position NED (3,), velocity NED (3,), R_ned_body (3, 3)) at SITL time t, or None."""
        with self._lock:
            n = len(self.t)
            if n < 2 or t < self.t[0] or t > self.t[-1] + max_extrapolate_s:
                return None
            i = min(max(bisect.bisect_right(self.t, t) - 1, 0), n - 2)
            t0, t1 = self.t[i], self.t[i + 1]
            p0, p1, v0, v1, q0, q1 = self.p[i], self.p[i + 1], self.v[i], self.v[i + 1], self.q[i], self.q[i + 1]
            exact = self._exact_at(t)
        if t >= t1:   # after the last sample: along its velocity
            p, v = exact if exact is not None else (p1 + v1 * (t - t1), v1)
            return p, v, quat_to_R(q1)
        a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        if exact is not None:
            p, v = exact
        else:   # the rebuilt samples at 50 Hz
            p, v = hermite(a, t1 - t0, p0, v0, p1, v1), (1 - a) * v0 + a * v1
        if np.dot(q0, q1) < 0:
            q1 = -q1
        q = (1 - a) * q0 + a * q1
        return p, v, quat_to_R(q / np.linalg.norm(q))

    def arrays(self):
        with self._lock:
            return np.array(self.t), np.array(self.p), np.array(self.q)


def quat_to_R(q) -> np.ndarray:
    """(w, x, y, z) of body -> NED (MAVLink's q1..q4) -> R_ned_body (3, 3)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

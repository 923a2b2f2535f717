"""The core's motion between frames: the body twists (or, with the ``imu`` propagation, the IMU
samples) buffered on the vehicle clock, integrated through the filter's prediction to a frame's
capture time (:meth:`Propagator.predict`), or into a copy of the filter for a forecast while no
frame comes (:meth:`Propagator.forecast`). One per :class:`estimator.core.EstimatorCore`; it
holds no filter of its own: the core passes the one to move.
"""
from __future__ import annotations

import copy

import numpy as np

from estimator.buffers import ImuBuffer, TwistBuffer
from estimator.filter import TagEKF
from estimator.types import ImuSample, Twist


class Propagator:
    """``cfg``: the core's filter values (``sigma_v``, ``sigma_w_deg``, ``stale_sigma_v``,
    ``telemetry_timeout_s``, ``rates_delay_ms``); ``use_imu``: the ``imu`` propagation."""

    # IMU samples either side of the interval: the state's IMU time is the frame's plus the
    # time-offset estimate (its prior is 50 ms), and the first and last samples are held beyond.
    IMU_MARGIN_US = 100_000

    def __init__(self, cfg: dict, use_imu: bool):
        self.use_imu = use_imu
        self.timeout_s = cfg["telemetry_timeout_s"]
        self.twists = TwistBuffer(rates_delay_s=1e-3 * float(cfg.get("rates_delay_ms", 0.0)))
        self.imu = ImuBuffer()
        sv, sw = cfg["sigma_v"], np.radians(cfg["sigma_w_deg"])
        self.Sigma_w = np.diag([sv * sv] * 3 + [sw * sw] * 3)
        ss = cfg["stale_sigma_v"]
        self.Sigma_w_stale = np.diag([ss * ss] * 3 + [max(sw, np.radians(30.0)) ** 2] * 3)
        self._coast_cache: tuple | None = None   # imu: (filter key, time, forecast filter) of the last forecast

    def add_twist(self, tw: Twist) -> None:
        self.twists.add(tw)

    def add_imu(self, s: ImuSample) -> None:
        """An IMU sample on the vehicle clock (``imu`` propagation; ignored by the others)."""
        if self.use_imu:
            self.imu.add(s)

    def reset(self) -> None:
        """A new vehicle clock: nothing buffered on the old one is kept."""
        self.twists = TwistBuffer(self.twists.horizon_us * 1e-6, self.twists.rates_delay_us * 1e-6)
        self.imu = ImuBuffer()
        self._coast_cache = None

    def predict_imu(self, flt: TagEKF, time_us: int, t_from_us: int | None) -> bool:
        """``predict_imu`` of ``flt`` to the frame stamped ``time_us`` (from ``t_from_us``; None:
        the IMU state starts there); True if the IMU is stale (no sample within
        ``telemetry_timeout_s`` of the frame: the last one is held)."""
        t0 = time_us if t_from_us is None else t_from_us
        samples = self.imu.window(t0 - self.IMU_MARGIN_US, time_us + self.IMU_MARGIN_US)
        latest = self.imu.latest_time()
        if samples is None or latest is None:
            return True
        flt.predict_imu(time_us * 1e-6, samples)
        return time_us - latest > self.timeout_s * 1e6

    def _predict_twists(self, flt: TagEKF, t_from_us: int, time_us: int) -> tuple[bool, list]:
        """``flt`` predicted from ``t_from_us`` to ``time_us`` on the buffered twists: (stale, the
        twist segments (dt, v, w, stale))."""
        stale = False
        segs = self.twists.segments(t_from_us, time_us, int(self.timeout_s * 1e6))
        for dt, v, w, is_stale in segs:
            flt.predict(dt, v, w, self.Sigma_w_stale if is_stale else self.Sigma_w, measured=not is_stale)
            stale |= is_stale
        return stale, segs

    def predict(self, flt: TagEKF, t_from_us: int, time_us: int) -> tuple[bool, list]:
        """Move ``flt`` from its time ``t_from_us`` to ``time_us`` and drop what it no longer
        needs: (stale, the twists' (dt, v, w) over the interval, for the live tag audit)."""
        if self.use_imu:
            stale = self.predict_imu(flt, time_us, t_from_us)
            # the twists still describe the motion for the live tag audit
            segs = self.twists.segments(t_from_us, time_us, int(self.timeout_s * 1e6))
            self.imu.prune(time_us)
        else:
            stale, segs = self._predict_twists(flt, t_from_us, time_us)
        self.twists.prune(time_us)
        return stale, [(dt, v, w) for dt, v, w, _ in segs]

    def forecast(self, real: TagEKF, t_real_us: int, time_us: int, key: tuple) -> tuple[TagEKF, bool]:
        """A copy of ``real`` (at ``t_real_us``) predicted to ``time_us``, and whether it is stale;
        ``real`` does not move. ``key`` names the state of ``real`` (it changes with every frame
        and reset): with the IMU, a forecast continues the previous one while the key is the
        same (a gap's IMU samples are integrated once, not again at every forecast)."""
        cache = self._coast_cache if self.use_imu else None
        if cache is not None and cache[0] == key and cache[1] <= time_us:
            flt, t_from = cache[2], cache[1]
        else:
            flt = copy.deepcopy(real, memo={id(real.camera): real.camera, id(real.tagmap): real.tagmap})
            t_from = t_real_us
        if self.use_imu:
            stale = self.predict_imu(flt, time_us, t_from)
            self._coast_cache = (key, time_us, flt)
        else:
            stale, _ = self._predict_twists(flt, t_real_us, time_us)
        return flt, stale

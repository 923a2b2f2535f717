"""What the fake autopilot's EKF keeps of the external-vision samples it receives, and with what
noise: ArduPilot's EKF3 and PX4's EKF2 intake rules on the fusion times the time rules assign
(:mod:`link.fakevehicle.timerules`), with the constants of :mod:`link.autopilots`.
"""
from __future__ import annotations

import numpy as np

from link.autopilots import (AP_ERR_NORM_DEFAULT, AP_EXTNAV_INTERVAL_MIN_MS, AP_VISO_POS_M_NSE_MIN,
                             AP_VISO_YAW_M_NSE_MIN, PX4_EV_MIN_OBS_INTERVAL_US, ardupilot_noise)


class ExtNavIntake:
    """Which external-vision samples the autopilot's EKF keeps, and with what noise (link/autopilots.py).

    Pure bookkeeping on the fusion times the time rules assign (us, autopilot clock):

    - ``ardupilot``: ``NavEKF3_core::writeExtNavData`` keeps a sample only when its (ms) time is
      at least ``extNavIntervalMin_ms`` (20) after the last one it stored, as uint32 arithmetic
      (an earlier one wraps and is kept); ODOMETRY only in MAV_FRAME_LOCAL_FRD / BODY_FRD
      (``GCS_MAVLINK::handle_odometry``). The noise it fuses with: :func:`link.autopilots.ardupilot_noise`.
    - ``px4``: ``EstimatorInterface::setExtVisionData`` keeps a sample only when its fusion time
      is at least ``_min_obs_interval_us`` (10 ms with the defaults) after the newest one
      buffered ("EV data too fast").
    - ``ideal``: keeps everything.

    :meth:`take` returns None (kept) or why it was dropped; ``fused`` / ``dropped`` count them.
    """

    def __init__(self, flavour: str, viso_pos_m_nse: float = AP_VISO_POS_M_NSE_MIN,
                 viso_yaw_m_nse: float = AP_VISO_YAW_M_NSE_MIN, err_norm: str = AP_ERR_NORM_DEFAULT,
                 ext_nav: str | None = None):
        self.flavour = flavour
        self.viso_pos_m_nse, self.viso_yaw_m_nse, self.err_norm = viso_pos_m_nse, viso_yaw_m_nse, err_norm
        ardupilot_noise(np.eye(6), viso_pos_m_nse, viso_yaw_m_nse, err_norm)   # an unknown norm raises here
        self.fused: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.reset()

    def reset(self) -> None:
        """A reboot: the EKF starts with nothing stored."""
        self._last_ms: int | None = None     # EKF3 extNavMeasTime_ms
        self._newest_us: int | None = None   # EKF2's newest buffered sample

    def take(self, kind: str, assigned_us: int, fields: dict) -> str | None:
        why = self._why_dropped(kind, int(assigned_us), fields)
        book = self.dropped if why else self.fused
        key = why or kind
        book[key] = book.get(key, 0) + 1
        return why

    def _why_dropped(self, kind: str, t_us: int, f: dict) -> str | None:
        if self.flavour == "ardupilot":
            if kind == "ODOMETRY" and (int(f["frame_id"]), int(f["child_frame_id"])) != (20, 12):
                return "odometry_frame"   # only MAV_FRAME_LOCAL_FRD / MAV_FRAME_BODY_FRD
            t_ms = t_us // 1000
            if self._last_ms is not None and (t_ms - self._last_ms) % 2 ** 32 < AP_EXTNAV_INTERVAL_MIN_MS:
                return "too_soon"          # writeExtNavData: extNavIntervalMin_ms
            self._last_ms = t_ms
        elif self.flavour == "px4":
            if self._newest_us is not None and t_us < self._newest_us + PX4_EV_MIN_OBS_INTERVAL_US:
                return "too_soon"          # setExtVisionData: "EV data too fast"
            self._newest_us = t_us
        return None

    def noise(self, covariance) -> dict | None:
        """The noise EKF3 fuses a kept sample with (ArduPilot), None for the others."""
        if self.flavour != "ardupilot":
            return None
        return ardupilot_noise(covariance, self.viso_pos_m_nse, self.viso_yaw_m_nse, self.err_norm)

    def status(self) -> dict:
        return dict(fused=dict(self.fused), dropped=dict(self.dropped), viso_pos_m_nse=self.viso_pos_m_nse,
                    viso_yaw_m_nse=self.viso_yaw_m_nse, err_norm=self.err_norm)

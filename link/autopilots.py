"""What ArduPilot and PX4 do with TagNav's messages, as numbers: each one defined here once, with
the source file it is read from, and imported by both the link (:mod:`link.mavlink`) and the fake
autopilot (:mod:`link.fakevehicle`), so that CI checks the link against the same facts.

Sources: ArduPilot master of 2025 (ArduPilot/ardupilot; 4.5 and 4.6 where said), PX4 main of
2026 (PX4/PX4-Autopilot). docs/setup-ardupilot.md, docs/setup-px4.md and docs/mavlink-sharing.md
say what each means for a user. Pure numbers and arithmetic: no sockets, no clock.
"""
from __future__ import annotations

import math

import numpy as np

# ---------------------------------------------------------------------------------------- ArduPilot
# libraries/AP_NavEKF3/AP_NavEKF3.h extNavIntervalMin_ms: NavEKF3_core::writeExtNavData
# (AP_NavEKF3_Measurements.cpp) refuses a sample whose (jitter-corrected, ms) time is less than
# this after the last one it stored: at most 50 Hz of ExtNav, a second message with the same
# time is dropped.
AP_EXTNAV_INTERVAL_MIN_MS = 20
AP_EXTNAV_MAX_HZ = 1000.0 / AP_EXTNAV_INTERVAL_MIN_MS

# libraries/AP_VisualOdom/AP_VisualOdom.cpp: VISO_POS_M_NSE (m) and VISO_YAW_M_NSE (rad),
# @Range 0.1-10 and 0.05-1, default 0.2 each; AP_VisualOdom_MAV.cpp handle_pose_estimate:
# posErr = constrain(posErr, VISO_POS_M_NSE, 100), angErr = constrain(angErr, VISO_YAW_M_NSE, 1.5).
AP_VISO_POS_M_NSE_MIN, AP_VISO_POS_M_NSE_MAX, AP_VISO_POS_M_NSE_DEFAULT = 0.1, 10.0, 0.2
AP_VISO_YAW_M_NSE_MIN, AP_VISO_YAW_M_NSE_MAX, AP_VISO_YAW_M_NSE_DEFAULT = 0.05, 1.0, 0.2
AP_POS_ERR_MAX_M = 100.0
AP_ANG_ERR_MAX_RAD = 1.5
# AP_NavEKF3_PosVelFusion.cpp: horizontal R_OBS = sq(constrain(posErr, 0.01, 100)),
# posDownObsNoise = sq(constrain(posErr, 0.1, 10)).
AP_EKF3_HORIZ_NOISE_MIN_M = 0.01
# VISO_POS_M_NSE's documented 0.1 m minimum is not enforced (AP_VisualOdom_MAV.cpp takes
# constrain_float(posErr, VISO_POS_M_NSE, 100)): what bounds it is EKF3's 0.01 m, the least
# advised, and flown in the SITL (docs/setup-ardupilot.md, section 9: better than 0.02 m in every
# condition flown).
AP_VISO_POS_M_NSE_USABLE_MIN = AP_EKF3_HORIZ_NOISE_MIN_M
AP_VISO_POS_M_NSE_ADVICE_MIN = AP_EKF3_HORIZ_NOISE_MIN_M
AP_EKF3_VERT_NOISE_MIN_M, AP_EKF3_VERT_NOISE_MAX_M = 0.1, 10.0
# AP_NavEKF3_Measurements.cpp writeExtNavData: yawAngErr = MAX(angErr, radians(5.0f)).
AP_EKF3_YAW_NOISE_MIN_RAD = math.radians(5.0)

# libraries/AP_VisualOdom/AP_VisualOdom.h AP_VISUALODOM_TIMEOUT_MS: vision is reported unhealthy
# (SYS_STATUS, MAV_SYS_STATUS_SENSOR_VISION_POSITION) when no sample arrived for this long.
AP_VISUALODOM_TIMEOUT_MS = 300

# libraries/AP_RTC/JitterCorrection.h (GCS_MAVLINK's lag_correction): max_lag_ms, convergence_loops.
AP_JITTER_MAX_LAG_MS = 500
AP_JITTER_CONVERGENCE_LOOPS = 100
# libraries/AP_VisualOdom/AP_VisualOdom.cpp VISO_DELAY_MS: default 10, @Range 0-250 (EKF3's
# buffer reaches no further back).
AP_VISO_DELAY_MS_DEFAULT = 10
AP_VISO_DELAY_MS_MAX = 250

# The norm ArduPilot turns the sent covariance diagonal into (posErr from cov[0], cov[6], cov[11];
# angErr from cov[15], cov[18], cov[20]): GCS_Common.cpp handle_common_vision_position_estimate_data
# and handle_odometry. "cbrt": cbrtf(sq(a) + sq(b) + sq(c)) (4.5, 4.6 and the 2025 master read);
# "sqrt": sqrtf(a + b + c) (later masters).
AP_ERR_NORMS = ("cbrt", "sqrt")
AP_ERR_NORM_DEFAULT = "cbrt"

# ---------------------------------------------------------------------------------------------- PX4
# src/lib/timesync/Timesync.hpp
PX4_TIMESYNC_ALPHA_GAIN_INITIAL = 0.05
PX4_TIMESYNC_BETA_GAIN_INITIAL = 0.05
PX4_TIMESYNC_ALPHA_GAIN_FINAL = 0.003
PX4_TIMESYNC_BETA_GAIN_FINAL = 0.003
PX4_TIMESYNC_CONVERGENCE_WINDOW = 500        # samples before sync_stamp(usec) stops giving the arrival
PX4_TIMESYNC_MAX_RTT_US = 10_000             # MAX_RTT_SAMPLE: a round trip this long or longer is not used
PX4_TIMESYNC_MAX_DEVIATION_US = 100_000      # MAX_DEVIATION_SAMPLE
PX4_TIMESYNC_MAX_CONSECUTIVE_HIGH_DEVIATION = 10
# src/modules/mavlink/mavlink_main.cpp: onboard mode streams TIMESYNC requests at 10 Hz.
PX4_TIMESYNC_RATE_HZ = 10.0
# src/modules/ekf2/EKF/estimator_interface.cpp setExtVisionData: a sample whose fusion time is
# less than _min_obs_interval_us after the newest one buffered is dropped ("EV data too fast").
# _min_obs_interval_us = (imu time - delayed horizon) / (_obs_buffer_length - 1), the buffers
# sized in initialise_interface: with the defaults (EKF2_PREDICT_US 10 ms, EKF2_DELAY_MAX 200 ms:
# 20 IMU slots, the observation buffer min(30, 20) = 20) about 190 ms / 19 = 10 ms (older
# versions sized them by the longest sensor delay, EKF2_GPS_DELAY 110 ms: 110 / 11, the same).
PX4_EV_MIN_OBS_INTERVAL_US = 10_000
# src/modules/ekf2/EKF/common.h EV_MAX_INTERVAL: EKF2 starts vision fusion on samples less than this
# apart, and aid_sources/external_vision/ev_control.cpp stops it when the newest is older than
# 2 x EV_MAX_INTERVAL (isRecent(_time_last_ext_vision_buffer_push, 2 * EV_MAX_INTERVAL)).
PX4_EV_MAX_INTERVAL_US = 200_000
PX4_EV_TIMEOUT_US = 2 * PX4_EV_MAX_INTERVAL_US
# src/modules/ekf2/EKF2.cpp: VEHICLE_CMD_SET_GPS_GLOBAL_ORIGIN -> Ekf::setEkfGlobalOrigin, taken
# even before the filter has started; EKF/ekf_helper.cpp setAltOrigin then moves only the origin
# (its first branch, which resets the height above it, needs a valid local height), so the height
# the filter starts with is local and every LOCAL_POSITION_NED z after is off by the origin's
# altitude (PX4's SITL: +488 m). EKF2 starts within 2 s of boot (SITL: the height valid at 1.6 s);
# a PX4 is sent the origin once its heartbeat says its pre-flight checks pass (MAV_STATE_STANDBY,
# streams/HEARTBEAT.hpp) or once its clock reads this (link/mavlink/text.py Origin.held_for).
PX4_ORIGIN_UPTIME_US = 10_000_000
# ... and an origin sent again in flight, after an outage of the vision (PX4's SITL: tagnav run
# restarted, 1.4 s without estimates, EKF2 dead-reckoning), put every z after it 487 m off in the
# same way. A PX4 that has an origin reports it (streams/GPS_GLOBAL_ORIGIN.hpp, on request): each
# attempt asks this long first, and sends the origin only if the vehicle reports none that matches.
PX4_ORIGIN_ASK_US = 2_000_000


def ardupilot_err(variances, norm: str = AP_ERR_NORM_DEFAULT) -> float:
    """The one number ArduPilot makes of three variances of the sent diagonal (``norm``: "cbrt"
    or "sqrt", :data:`AP_ERR_NORMS`); NaN in the first: 0 (no covariance: the floor applies)."""
    a, b, c = (float(v) for v in variances)
    if math.isnan(a):
        return 0.0
    if norm == "cbrt":
        return float(np.cbrt(a * a + b * b + c * c))
    if norm == "sqrt":
        return math.sqrt(max(0.0, a + b + c))
    raise ValueError(f"ArduPilot covariance norm: expected one of {', '.join(AP_ERR_NORMS)}, got {norm!r}")


def ardupilot_noise(covariance, viso_pos_m_nse: float = AP_VISO_POS_M_NSE_DEFAULT,
                    viso_yaw_m_nse: float = AP_VISO_YAW_M_NSE_DEFAULT,
                    norm: str = AP_ERR_NORM_DEFAULT) -> dict:
    """What EKF3 fuses of a sent 6x6 covariance (x y z roll pitch yaw): its own numbers and the sent ones.

    ``pos_err_sent`` / ``ang_err_sent``: the norm of the diagonal (m, rad); ``horizontal_m``,
    ``vertical_m``, ``yaw_rad``: the 1-sigma noise EKF3 fuses with, after VISO_POS_M_NSE /
    VISO_YAW_M_NSE (AP_VisualOdom_MAV.cpp) and EKF3's own floors (0.01 m horizontal, 0.1 m
    vertical, 5 deg yaw)."""
    d = np.diag(np.asarray(covariance, dtype=float))
    pos = ardupilot_err(d[:3], norm)
    ang = ardupilot_err(d[3:], norm)
    return dict(pos_err_sent=pos, ang_err_sent=ang, **ardupilot_fused(pos, ang, viso_pos_m_nse, viso_yaw_m_nse))


def ardupilot_fused(pos_err: float, ang_err: float, viso_pos_m_nse: float = AP_VISO_POS_M_NSE_DEFAULT,
                    viso_yaw_m_nse: float = AP_VISO_YAW_M_NSE_DEFAULT) -> dict:
    """The 1-sigma noise EKF3 fuses an estimate with, from the position and angle errors
    ArduPilot made of its covariance (:func:`ardupilot_err`): ``horizontal_m``, ``vertical_m``,
    ``yaw_rad``."""
    pos_used = min(max(pos_err, float(viso_pos_m_nse)), AP_POS_ERR_MAX_M)
    ang_used = min(max(ang_err, float(viso_yaw_m_nse)), AP_ANG_ERR_MAX_RAD)
    return dict(horizontal_m=min(max(pos_used, AP_EKF3_HORIZ_NOISE_MIN_M), AP_POS_ERR_MAX_M),
                vertical_m=min(max(pos_used, AP_EKF3_VERT_NOISE_MIN_M), AP_EKF3_VERT_NOISE_MAX_M),
                yaw_rad=max(ang_used, AP_EKF3_YAW_NOISE_MIN_RAD))

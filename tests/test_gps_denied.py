"""The imu propagation in the service against a GPS-denied autopilot.

Offline: the estimation core fed simulated IMU samples (link/fakevehicle/ins.py's IMU, the
ICM-42688-P model) and tag corners on the vehicle clock. Live: one short flight of the fake
vehicle's gps-denied autopilot (its INS, its IMU in HIGHRES_IMU) against the service.
"""
import copy
from collections import namedtuple

import numpy as np

from estimator.frames import map_to_ned
from gcs.config import SCHEMA
from estimator.buffers import ImuBuffer
from estimator.core import TRACKING, EstimatorCore
from link.fakevehicle.ins import ImuSimulator, InsOptions
from link.fakevehicle.scenario import load_scenario, simulate_measurements
from link.types import ImuSample, Twist
from tests.helpers import assert_frames_accounted, tx_withheld

Det = namedtuple("Det", "tag_id corners")
BOOT_US = 7_000_000          # the vehicle clock at the flight's t = 0


def _core(sc, **kw):
    cfg = {k: o.default for k, o in SCHEMA["filter"].items()}
    cfg.update(kw)
    return EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), cfg)


def _fly_imu(core, sc, t_end, rng, dropout=(), coast_at=()):
    """IMU at 200 Hz and twists at 30 Hz (the twists are not used by imu), frames at 30 Hz;
    ``coast_at``: flight times at which to ask for a forecast (results kept apart)."""
    imu = ImuSimulator(sc.trajectory, sc.duration, 200.0, rng=np.random.default_rng(5), bias_scale=0.25)
    tags = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in tags])
    sizes = np.array([sc.tagmap[i].size for i in tags])
    frames, coasts = [], []
    pending = sorted(coast_at)
    for t in np.arange(0.0, t_end, 1.0 / 30.0):
        ts, acc, gyro = imu.next_samples(t + 0.02)      # the IMU runs a little ahead of the camera
        for k in range(ts.size):
            core.add_imu(ImuSample(BOOT_US + int(round(ts[k] * 1e6)), acc[k], gyro[k]))
        v, w = sc.trajectory.twist(t)
        core.add_twist(Twist(BOOT_US + int(t * 1e6), v, w, "test"))
        while pending and pending[0] <= t:
            tc = pending.pop(0)
            coasts.append((tc, core.coast(BOOT_US + int(tc * 1e6)), sc.trajectory.pose(tc)))
        if any(a <= t < b for a, b in dropout):
            continue
        T_vi = sc.trajectory.pose(t)
        uv, vis = simulate_measurements(sc.camera, sc.T_cv, T_vi, T_it, sizes, sc.sigma_px, rng)
        dets = [Det(i, uv[k]) for k, i in enumerate(tags) if vis[k]]
        frames.append((t, core.process_frame(None, BOOT_US + int(t * 1e6), seq=len(frames) + 1, detections=dets),
                       T_vi))
    return frames, coasts


def _err_sigma(res, T_vi):
    p_map = -T_vi[:3, :3].T @ T_vi[:3, 3]
    err = res.estimate.position_ned - map_to_ned()[:3, :3] @ p_map
    return err, np.sqrt(np.diag(res.estimate.covariance)[:3])


def test_core_with_imu_propagation_tracks_sls_and_coasts_on_a_copy():
    sc = load_scenario("sls")
    core = _core(sc, propagation="imu")
    assert core.use_imu and core.fcfg.propagation == "imu"
    frames, coasts = _fly_imu(core, sc, 14.0, np.random.default_rng(1), dropout=[(9.0, 10.0)],
                              coast_at=[9.3, 9.6, 9.9])
    tracked = [(t, r, T) for t, r, T in frames if r.estimate is not None and t > 4.0]
    assert len(tracked) > 200 and frames[-1][1].state == TRACKING
    err = np.array([_err_sigma(r, T)[0] for _, r, T in tracked])
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.01
    # the forecasts through the 1 s gap: sent with a covariance that covers their error
    assert len(coasts) == 3 and all(r is not None and r.estimate is not None for _, r, _ in coasts)
    for _, r, T in coasts:
        e, s = _err_sigma(r, T)
        assert np.all(np.abs(e) <= 3 * s)
    # and they did not move the filter: the first frame after the gap predicts from 9.0 s
    after = next(r for t, r, _ in frames if t >= 10.0)
    assert after.estimate is not None and after.state == TRACKING
    # bounded buffer: what the filter no longer needs is gone
    assert len(core.imu) <= 200 * 0.4
    # a forecast that continues the previous one is the forecast made afresh
    fresh = copy.deepcopy(core)
    t_last = frames[-1][1].capture_time_us
    core.coast(t_last + 150_000)
    a, b = core.coast(t_last + 300_000), fresh.coast(t_last + 300_000)
    assert np.allclose(a.estimate.position_ned, b.estimate.position_ned, atol=1e-5)
    Pa, Pb = a.estimate.covariance, b.estimate.covariance
    assert np.max(np.abs(Pa - Pb)) <= 1e-3 * np.max(np.abs(Pb))   # the split intervals differ to second order


def test_imu_buffer_orders_drops_repeats_and_bounds():
    buf = ImuBuffer(horizon_s=1.0)
    for k in [0, 2, 1, 3, 3]:
        buf.add(ImuSample(k * 5000, [0, 0, -9.8], [0, 0, k]))
    s = buf.window(0, 15000)
    assert np.allclose(s.t, [0.0, 0.005, 0.010, 0.015]) and np.allclose(s.gyro[:, 2], [0, 1, 2, 3])
    assert buf.out_of_order == 2
    for k in range(4, 1000):
        buf.add(ImuSample(k * 5000, [0, 0, -9.8], [0, 0, 0]))
    assert len(buf) <= 2 * 200 + 2
    assert ImuBuffer().window(0, 1) is None


def test_link_scales_scaled_and_raw_imu_and_prefers_highres_imu():
    """SCALED_IMU / RAW_IMU in mg and mrad/s (as ArduPilot fills RAW_IMU) reach on_imu in SI;
    while HIGHRES_IMU streams, the lesser ones are not used twice. Real MAVLink 2 bytes,
    decoded by pymavlink, into the link's handlers."""
    from link.mavlink import MavlinkLink, mavlink2

    def wire(msg):
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        return mavlink2.MAVLink(None).decode(bytearray(msg.pack(mav)))

    got = []
    link = MavlinkLink("udpin:127.0.0.1:0", on_imu=got.append)
    link._on_RAW_IMU(wire(mavlink2.MAVLink_raw_imu_message(1_500_000, 0, 0, -1000, 0, 3, 0, 0, 0, 0)))
    link._on_SCALED_IMU(wire(mavlink2.MAVLink_scaled_imu_message(1600, 10, -20, -1000, 5, 0, -7, 0, 0, 0)))
    link._on_RAW_IMU(wire(mavlink2.MAVLink_raw_imu_message(1_610_000, 0, 0, -1000, 0, 3, 0, 0, 0, 0)))   # lesser
    assert [g.time_us for g in got] == [1_500_000, 1_600_000]
    assert np.allclose(got[0].gyro, [0, 3e-3, 0]) and np.allclose(got[0].accel, [0, 0, -9.80665])
    assert np.allclose(got[1].accel, [0.0980665, -0.196133, -9.80665]) and np.allclose(got[1].gyro, [5e-3, 0, -7e-3])
    link._on_HIGHRES_IMU(wire(mavlink2.MAVLink_highres_imu_message(1_700_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03,
                                                                     0, 0, 0, 0, 0, 0, 0, 0x3F)))
    link._on_SCALED_IMU(wire(mavlink2.MAVLink_scaled_imu_message(1710, 0, 0, -1000, 0, 0, 0, 0, 0, 0)))
    assert len(got) == 3 and np.allclose(got[2].accel, [0.1, 0.2, -9.8]) and link.imu_duplicates == 2


def test_gps_denied_autopilot_with_imu_propagation_live():
    """15 s of SLS, perfect map: the gps-denied autopilot streams its IMU at the rate asked
    (200 Hz), its INS fuses the estimates it gets, and the imu propagation's estimates are
    accurate and covered by their covariance."""
    from gcs.demo import fly

    res = fly("sls", duration=15.0, mode="tie", log=lambda *_: None, autopilot="gps-denied", propagation="imu")
    v, s = res["vehicle"], res["service"]
    assert res["propagation"] == "imu"
    assert s["mavlink"]["rates"].get("HIGHRES_IMU") == "accepted"
    ins = v["ins"]
    c = ins["counters"]
    print({k: c[k] for k in c if k.startswith("vision")}, v["estimates"], v["position_rmse_m"], v["within_3sigma"],
          "callbacks > 0.45 s:", int(np.sum(np.asarray(res["trace"]["latency_ms"]) > 450.0)))
    assert v["position_rmse_m"] <= 0.02
    assert v["within_3sigma"] >= 0.8
    # how many estimates there are is the CPU left over: on a starved machine most frames are
    # too old by the time they are ready (not sent, counted): 161 next to two busy loops (297
    # quiet; 114 before the imu predict took all of a frame's intervals in one array pass), 4-17
    # with the whole suite beside them as well. What must hold is that the INS fuses what it
    # gets: none refused as bad, hardly any gated, and all the others fused but those it got
    # too late for its history (0.5 s). No estimate left TagNav older than filter.max_age_ms
    # (150 ms), so a late one is the emulated autopilot's own delay on a starved machine: its
    # MAVLink callback ran that late (49 of 176 in one loaded suite run).
    assert c["vision_bad"] == 0 and c["vision_gated"] <= 0.05 * v["estimates"], c
    max_age_ms = SCHEMA["filter"]["max_age_ms"].default
    assert s["mavlink"]["tx_age_ms_max"] <= max_age_ms < 1e3 * InsOptions().history_s
    # How many estimates there are is the CPU left (tools/bench_service.py); what holds at any
    # speed: none vanished between the decoder and the link without a counter, and the INS's
    # rule on what reaches it (fused unless late for its history) holds for each that came.
    assert_frames_accounted(res)
    # every estimate sent reaches the autopilot on loopback, but for what the link withheld and
    # counted and those in flight when the vehicle stopped listening (its last 0.5 s)
    tail = 0.5 * v["estimates"] / max(1e-9, v["duration_s"] - v["first_estimate_t"]) + 2
    assert v["estimates"] >= s["estimates_sent"] - tx_withheld(s["mavlink"]) - tail, (v["estimates"], s["estimates_sent"])
    # Late for the INS is its history (history_s) passed by the time its MAVLink callback ran (the
    # INS is advanced to the wall clock): the vehicle process's scheduling. The trace has when
    # each callback ran (latency_ms, from usec) and the time it was fused at (t_assigned): every
    # estimate whose callback ran within half the history of that time is on time (the other
    # half: what the callback does before it fuses, and the telemetry threads advancing the INS
    # meanwhile), however many the CPU left.
    tr = res["trace"]
    callback_age_s = np.asarray(tr["t"]) + np.asarray(tr["latency_ms"]) / 1e3 - np.asarray(tr["t_assigned"])
    in_time = int(np.sum(callback_age_s <= InsOptions().history_s / 2))
    on_time = v["estimates"] - c["vision_late"]
    print("in time for the INS:", in_time, "of", len(callback_age_s), "on time:", on_time)
    assert on_time >= max(1, in_time) and c["vision_fused"] >= 0.9 * on_time, (in_time, c)
    assert v["reset_counter_max"] == 0


def test_the_gps_denied_ins_fuses_only_what_the_ekfs_intake_keeps():
    """Two VISION_POSITION_ESTIMATEs 10 ms apart, real MAVLink bytes to the fake ArduPilot on
    loopback: EKF3's intake keeps the first and drops the second (``writeExtNavData``'s 20 ms),
    and the gps-denied INS fuses the first only."""
    import time

    from pymavlink.dialects.v20 import ardupilotmega as apm
    from pymavlink import mavutil

    from link.fakevehicle.autopilot import FakeAutopilot
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions
    from tests.helpers import wait_for
    from tests.mavlink_peer import free_udp_port

    fv = FakeVehicle(load_scenario("sls"), VehicleOptions(autopilot="gps-denied", duration=10.0))
    assert fv.ins is not None
    port = free_udp_port()
    service = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
    fake = FakeAutopilot(f"udpout://127.0.0.1:{port}", flavour="ardupilot", time_rules="ideal", ext_nav="ardupilot",
                         clock=fv.true_clock_us, on_vision=fv._on_vision).start()
    try:
        fv._t0 = time.monotonic()   # the flight starts now (what FakeVehicle.start sets)
        assert service.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
        time.sleep(0.3)             # some IMU history for the INS
        t0 = fv.vehicle_time_us() - 50_000
        for k in range(2):
            usec = t0 + k * 10_000
            tr = fv.truth(fv.flight_time(usec))
            p, rpy = tr["position_ned"], tr["rpy"]
            cov = [0.0] * 21
            for i, j in ((0, 0), (1, 6), (2, 11), (3, 15), (4, 18), (5, 20)):
                cov[j] = 1e-4 if i < 3 else 1e-3
            service.mav.send(apm.MAVLink_vision_position_estimate_message(
                usec, float(p[0]), float(p[1]), float(p[2]), float(rpy[0]), float(rpy[1]), float(rpy[2]), cov, 0))
        assert wait_for(lambda: len(fake.reports) >= 2, 5.0)
        assert [r.fields["_dropped"] for r in fake.reports] == [None, "too_soon"]
        assert fv.received["VISION_POSITION_ESTIMATE"] == 2
        assert fv.ins.counters.vision_fused == 1, fv.ins.counters.as_dict()
    finally:
        fake.stop()
        service.close()

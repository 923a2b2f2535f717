"""Monte Carlo runner: schema, figures, reproducibility, and numbers against the truth."""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from estimator.stats import nees_band
from gcs.study import montecarlo as mc

REPO = Path(__file__).resolve().parents[1]


def _args(out, **kw):
    p = argparse.ArgumentParser()
    mc.configure(p)
    argv = ["--out", str(out), "--quiet"]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def _numbers(doc):
    """Everything numeric of the results except timings."""
    return [{k: v for k, v in c.items() if k not in ("elapsed_s",)} for c in doc["cells"]]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "run"
    rc = mc.run(_args(out, experiment="SLS", scenario="all-high,single-low", iterations=20, duration=10,
                      seed=5, workers=2))
    assert rc == 0
    return out


def test_small_run_writes_the_documented_schema_and_figures(small_run):
    doc = json.loads((small_run / "results.json").read_text())
    assert doc["schema"] == mc.SCHEMA and doc["seed"] == 5 and doc["divergence_threshold_m"] == 5.0
    assert [c["key"] for c in doc["cells"]] == ["SLS/all-high", "SLS/single-low"]
    for c in doc["cells"]:
        assert c["iterations"] == 20 and c["steps"] == 300 and c["rate_hz"] == 30.0 and c["gating"] is False
        assert len(c["per_iteration"]) == 20
        assert c["filters"] == ["ekf", "tie", "schmidt"]
        for m in ("tie", "ekf", "schmidt"):
            s = c["summary"][m]
            r = np.array([it[m]["rmse"] for it in c["per_iteration"]])
            assert s["median"] == pytest.approx(np.median(r)) and s["max"] == pytest.approx(r.max())
            assert s["min"] == pytest.approx(r.min())
            assert s["iqr"] == pytest.approx(np.subtract(*np.percentile(r, [75, 25])))
            assert s["diverged"] == sum(it[m]["diverged"] for it in c["per_iteration"]) == int(np.sum(r > 5))
            assert all(it[m]["nees"] > 0 for it in c["per_iteration"])
            assert s["nees_mean"] == pytest.approx(np.mean([it[m]["nees"] for it in c["per_iteration"]]))
        e, t, h = (c["summary"][m]["median"] for m in ("ekf", "tie", "schmidt"))
        assert c["improvement_pct"]["median"] == pytest.approx(100 * (e - t) / e)
        assert c["improvement_schmidt_pct"]["median"] == pytest.approx(100 * (t - h) / t)
        # the consider filter does not over-trust the tags: its NEES is far below the TIE-EKF's
        assert c["summary"]["schmidt"]["nees_mean"] < 0.5 * c["summary"]["tie"]["nees_mean"]
        assert c["updates"]["schmidt"]["tags_used"] == c["updates"]["tie"]["tags_used"] > 0
        lo, hi = c["nees_band_95"]
        assert lo < 6 < hi
    rows = list(csv.DictReader(open(small_run / "results.csv")))
    assert len(rows) == 2 * 20 * 3 and {r["filter"] for r in rows} == {"tie", "ekf", "schmidt"}
    for m in ("tie", "schmidt"):
        first = doc["cells"][0]["per_iteration"][3][m]["rmse"]
        assert float(next(r for r in rows if r["iteration"] == "3" and r["filter"] == m)["rmse_m"]) == \
            pytest.approx(first, rel=1e-5)
    table = mc.markdown_table(doc)
    assert "Schmidt median" in table and "Schmidt/TIE impr. median %" in table and table.count("\n") == 4
    for name in ("fig2_rmse_boxplots.png", "fig3_extreme_histogram.png", "fig4_extreme_errors.png", "nees.png"):
        data = (small_run / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


def test_same_seed_same_numbers_any_worker_count(small_run, tmp_path):
    doc1 = json.loads((small_run / "results.json").read_text())
    # one worker, one cell: the cell's stream depends on (seed, experiment, scenario) only
    rc = mc.run(_args(tmp_path / "again", experiment="SLS", scenario="all-high", iterations=20, duration=10,
                      seed=5, workers=1, no_figures=True))
    assert rc == 0
    doc2 = json.loads((tmp_path / "again" / "results.json").read_text())
    assert _numbers(doc2)[0] == _numbers(doc1)[0]
    other = mc.run_cell(mc.CellSpec("SLS", "all-high", 20, 6, duration=10.0))
    assert not np.allclose(other["per_iteration"]["tie"]["rmse"],
                           [it["tie"]["rmse"] for it in doc1["cells"][0]["per_iteration"]])


def test_filter_subset_sees_the_same_truth(small_run, tmp_path):
    """--filters ekf,tie (the paper's pair) gives the same EKF and TIE-EKF numbers as all three."""
    doc1 = json.loads((small_run / "results.json").read_text())
    rc = mc.run(_args(tmp_path / "pair", experiment="SLS", scenario="all-high", iterations=20, duration=10,
                      seed=5, workers=1, no_figures=True, filters="tie,ekf"))
    assert rc == 0
    doc2 = json.loads((tmp_path / "pair" / "results.json").read_text())
    c1, c2 = doc1["cells"][0], doc2["cells"][0]
    assert c2["filters"] == ["ekf", "tie"] and "schmidt" not in c2["summary"]
    assert c2["improvement_schmidt_pct"] is None
    for m in ("ekf", "tie"):
        assert c2["summary"][m] == c1["summary"][m]
    assert c2["improvement_pct"] == c1["improvement_pct"]


def test_bad_filter_name_fails_clearly(tmp_path, capsys):
    assert mc.run(_args(tmp_path / "x", iterations=2, filters="ekf,consider")) == 2
    err = capsys.readouterr().err
    assert "--filters" in err and "consider" in err and "schmidt" in err


def test_truth_corners_match_the_fake_vehicle_simulation():
    """The Monte Carlo's vectorised truth = link.fakevehicle.scenario.simulate_measurements, draw for draw."""
    from link.fakevehicle.scenario import load_scenario, sample_tag_poses, simulate_measurements

    sc = load_scenario("3dc")
    inst = sc.install["extreme"]
    ids = sc.tagmap.ids
    T_bar, _, sizes = sc.tagmap.arrays(ids)
    N = 7
    T_tags = np.broadcast_to(T_bar, (N,) + T_bar.shape).copy()
    T_tags[:, [ids.index(i) for i in inst.ids]] = sample_tag_poses(sc.tagmap, inst.ids, inst.Sigma,
                                                                   np.random.default_rng(3), N)
    T_true = sc.trajectory.pose(np.linspace(0.0, sc.duration, 50))
    ref_c, ref_v = simulate_measurements(sc.camera, sc.T_cv_true, T_true[10:40, None], T_tags[None], sizes, 1.0,
                                         np.random.default_rng(9))
    c, v = mc._TruthCorners(sc.camera, sc.T_cv_true, T_true, T_tags, sizes).measure(10, 40, 1.0,
                                                                                  np.random.default_rng(9))
    assert 0.2 < ref_v.mean() < 1.0                  # some tags in view, some not
    np.testing.assert_array_equal(v, ref_v)
    np.testing.assert_allclose(c, ref_c, rtol=0, atol=1e-9)


def test_mount_draws_per_iteration():
    """--mount-draws: iteration n's corners are the fake vehicle's seen through its own mount
    exp(e_n^) T_cv, e_n ~ N(0, diag(mount_error^2)); without a mount error (SLS) the run is the
    fixed-mount run, draw for draw."""
    from estimator import lie
    from link.fakevehicle.scenario import load_scenario, simulate_measurements

    sc = load_scenario("3dc")
    T_cv = mc.draw_mounts(sc, 20000, np.random.default_rng(1))
    e = lie.se3_log(T_cv @ lie.se3_inverse(sc.T_cv))
    np.testing.assert_allclose(e.std(0), np.abs(sc.mount_error), rtol=0.03)
    assert np.abs(e.mean(0)).max() < 0.05 * np.abs(sc.mount_error).max()
    # per-iteration truth = the fake vehicle's, with mounts far apart (up to 70 deg about the
    # optical axis and 0.4 m); the last one puts the camera 2.5 m behind the wall looking back
    # (same pixels mirrored, but the tags' backs): each iteration's own camera centre decides
    # what faces it
    T_bar, _, sizes = sc.tagmap.arrays(sc.tagmap.ids)
    N = 5
    mounts = lie.se3_exp(np.array([[0.5 * n / N, 0.0, 0.0, 0.0, 0.0, np.radians(70.0) * (n - 2) / 2]
                                   for n in range(N)])) @ sc.T_cv
    behind = np.diag([-1.0, 1.0, -1.0, 1.0])
    behind[2, 3] = 5.0
    mounts[4] = behind @ sc.T_cv
    T_tags = np.broadcast_to(T_bar, (N,) + T_bar.shape)
    T_true = sc.trajectory.pose(np.linspace(0.0, sc.duration, 50))
    c, v = mc._TruthCorners(sc.camera, mounts, T_true, T_tags, sizes).measure(10, 40, 0.0, np.random.default_rng(9))
    for n in range(N):
        ref_c, ref_v = simulate_measurements(sc.camera, mounts[n], T_true[10:40, None], T_tags[None, n], sizes, 0.0,
                                             np.random.default_rng(9))
        np.testing.assert_array_equal(v[:, n], ref_v[:, 0])
        np.testing.assert_allclose(c[:, n], ref_c[:, 0], rtol=0, atol=1e-9)
    assert v[:, 2].mean() > 0.3 and 0 < v[:, 0].mean() < v[:, 2].mean()        # the turned mounts see less
    assert not v[:, 4].any()                                                     # backs of the tags
    p_c = lie.transform_points((mounts[4] @ T_true[10:40, None]) @ T_tags[4][None], np.zeros(3))
    assert np.mean((p_c[..., 2] > 0) & sc.camera.in_image(sc.camera.project_ideal(p_c))) > 0.3  # but in view
    kw = dict(duration=2.0, filters=("tie",))
    fixed = mc.run_cell(mc.CellSpec("3DC", "single-low", 8, 3, **kw))
    drawn = mc.run_cell(mc.CellSpec("3DC", "single-low", 8, 3, mount_draws=True, **kw))
    assert np.all(fixed["per_iteration"]["tie"]["rmse"] != drawn["per_iteration"]["tie"]["rmse"])
    sls = [mc.run_cell(mc.CellSpec("SLS", "single-low", 8, 3, mount_draws=d, **kw)) for d in (False, True)]
    np.testing.assert_array_equal(sls[0]["per_iteration"]["tie"]["rmse"], sls[1]["per_iteration"]["tie"]["rmse"])


def test_perfect_map_filters_agree_and_are_consistent(tmp_path):
    """With zero installation error TIE-EKF is the EKF, the error is small and the NEES is chi2(6)."""
    text = (REPO / "configs/scenarios/sls.toml").read_text()
    text = text.replace('"../maps/lab3.toml"', f'"{REPO}/configs/maps/lab3.toml"')
    text = text.replace('"../cameras/bebop2.yaml"', f'"{REPO}/configs/cameras/bebop2.yaml"')
    text += '\n[install.perfect]\nids = [1]\nsigma_xyz = [0.0, 0.0, 0.0]\nsigma_rpy_deg = [0.0, 0.0, 0.0]\n'
    f = tmp_path / "perfect.toml"
    f.write_text(text)
    N = 60
    res = mc.run_cell(mc.CellSpec(str(f), "perfect", N, 1, duration=8.0))
    tie, ekf = res["per_iteration"]["tie"], res["per_iteration"]["ekf"]
    np.testing.assert_allclose(tie["rmse"], ekf["rmse"], rtol=1e-9)
    np.testing.assert_allclose(res["per_iteration"]["schmidt"]["rmse"], ekf["rmse"], rtol=1e-9)
    assert np.median(tie["rmse"]) < 0.05 and not tie["diverged"].any()
    # average NEES over runs and steps: inside the 95 % band of chi2(6 N K) / (N K)-ish limits
    band = nees_band(6, N)
    per_step = res["series"]["tie"]["nees_mean"][30:]
    assert band[0] < np.mean(per_step) < band[1] * 1.2, np.mean(per_step)
    assert np.mean((per_step > band[0]) & (per_step < band[1])) > 0.8


def test_installation_error_hurts_the_ekf_more():
    """all-high: the EKF's RMSE grows well beyond the TIE-EKF's on the same truth."""
    res = mc.run_cell(mc.CellSpec("SLS", "all-high", 30, 2, duration=8.0, filters=("ekf", "tie")))
    tie, ekf = res["per_iteration"]["tie"]["rmse"], res["per_iteration"]["ekf"]["rmse"]
    assert np.median(ekf) > 1.5 * np.median(tie)
    assert np.median(ekf) > 0.1                    # 5 cm / 5 deg tags do move the EKF by decimetres


def test_nees_band():
    lo, hi = nees_band(6, 1)
    assert lo == pytest.approx(1.2373, abs=1e-3) and hi == pytest.approx(14.449, abs=1e-3)
    lo, hi = nees_band(6, 200)
    assert lo == pytest.approx(5.52, abs=0.02) and hi == pytest.approx(6.49, abs=0.02)


def test_bad_names_fail_clearly(tmp_path, capsys):
    assert mc.run(_args(tmp_path / "x", experiment="SLS", scenario="extreme", iterations=2)) == 2
    assert "unknown scenario 'extreme'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no such file"):
        mc.run_cell(mc.CellSpec("XYZ", "all-high", 2))


def test_paper_cell_list():
    cells = mc.paper_cells(seed=7)
    assert len(cells) == 13 and sum(c.iterations for c in cells) == 12 * 200 + 400
    assert cells[-1].key == "3DC/extreme" and not any(c.gating for c in cells)


def test_schmidt_gets_the_scenario_mount_error_as_consider_state():
    """3DC carries a fixed mount error: the Schmidt filter is given diag(mount_error^2) (SLS has
    none: no mount state); with it its NEES drops well below that of the perfect-mount Schmidt
    filter on the same truth, and the EKF / TIE-EKF numbers do not change."""
    from link.fakevehicle.scenario import load_scenario

    sc = load_scenario("3dc")
    np.testing.assert_allclose(mc.mount_covariance(sc), np.diag(sc.mount_error ** 2))
    assert np.all(sc.mount_error != 0) and mc.mount_covariance(load_scenario("sls")) is None
    kw = dict(duration=4.0, filters=("tie", "schmidt"))
    a = mc.run_cell(mc.CellSpec("3DC", "single-low", 20, 3, mount_consider=True, **kw))
    b = mc.run_cell(mc.CellSpec("3DC", "single-low", 20, 3, mount_consider=False, **kw))
    np.testing.assert_allclose(a["schmidt_mount_sigma"], np.abs(sc.mount_error))
    assert b["schmidt_mount_sigma"] is None
    np.testing.assert_array_equal(a["per_iteration"]["tie"]["rmse"], b["per_iteration"]["tie"]["rmse"])
    n_a, n_b = (np.mean(r["per_iteration"]["schmidt"]["nees"]) for r in (a, b))
    assert n_a < 0.3 * n_b, (n_a, n_b)


def test_augmented_filter_runs_in_the_same_monte_carlo():
    """--filters all adds the fully augmented filter (docs/schmidt.md) on the same truth: the
    TIE-EKF's numbers do not change, and the augmented filter tracks (RMSE of the same order)."""
    kw = dict(duration=4.0, iterations=12, seed=3)
    both = mc.run_cell(mc.CellSpec("SLS", "all-high", filters=tuple(mc._split("all", mc.FILTERS)), **kw))
    alone = mc.run_cell(mc.CellSpec("SLS", "all-high", filters=("tie",), **kw))
    assert mc.CellSpec("SLS", "all-high", filters=("augmented", "tie")).filters == ("tie", "augmented")
    np.testing.assert_array_equal(both["per_iteration"]["tie"]["rmse"], alone["per_iteration"]["tie"]["rmse"])
    r_aug, r_tie = both["per_iteration"]["augmented"]["rmse"], both["per_iteration"]["tie"]["rmse"]
    assert np.all(np.isfinite(r_aug)) and np.median(r_aug) < 2.0 * np.median(r_tie)


# ------------------------------------------------------------------ propagation study
def _prop_spec(**kw):
    base = dict(filters=("tie",), propagation=("twist", "twist-bias", "imu"), duration=2.0)
    base.update(kw)
    return mc.CellSpec(base.pop("experiment", "SLS"), base.pop("scenario", "single-low"), base.pop("iterations", 6),
                       base.pop("seed", 11), **base)


def test_propagation_models_see_the_same_truth(monkeypatch):
    """Every run of a cell is fed the same initial state and the same corners at every step, the
    two twist models on one input the same twists, and the INSs and the imu model the same IMU;
    the twist model on the ideal input gives the filter study's numbers to the last digit."""
    from estimator import filter as filt
    from estimator import imusim

    seen = {"init": [], "update": [], "predict": [], "imu": [], "ins_steps": []}

    class Spy(filt.TagEKF):
        def initialize(self, T_vi, P):
            seen["init"].append((self.config.propagation, np.array(T_vi), np.array(P)))
            super().initialize(T_vi, P)

        def update(self, ids, corners, mask=None, **kw):
            seen["update"].append((id(self), np.array(corners), np.array(mask)))
            return super().update(ids, corners, mask, **kw)

        def predict(self, dt, v, w, Sigma_w, measured=True):
            seen["predict"].append((id(self), np.array(v), np.array(w)))
            super().predict(dt, v, w, Sigma_w, measured)

        def predict_imu(self, t_frame, samples):
            seen["imu"].append(samples)
            super().predict_imu(t_frame, samples)

    class InsSpy(imusim.BatchIns):
        def step(self, t, acc, gyro):
            seen["ins_steps"].append((id(self), t, np.array(acc), np.array(gyro)))
            super().step(t, acc, gyro)

    monkeypatch.setattr(filt, "TagEKF", Spy)
    monkeypatch.setattr(imusim, "BatchIns", InsSpy)
    spec = _prop_spec()
    res = mc.run_cell(spec)
    labels = [r[0] for r in spec.runs]
    assert labels == ["twist/ideal", "twist-bias/ideal", "twist/gps-denied", "twist-bias/gps-denied", "imu"]
    assert len(seen["init"]) == 5
    for _, T, P in seen["init"][1:]:
        assert np.array_equal(T, seen["init"][0][1]) and np.array_equal(P, seen["init"][0][2])
    # corners: per step, the 5 runs in order, identical
    ups = seen["update"]
    assert len(ups) == 5 * res["steps"]
    for k in range(res["steps"]):
        step = ups[5 * k: 5 * k + 5]
        assert len({u[0] for u in step}) == 5
        for u in step[1:]:
            assert np.array_equal(u[1], step[0][1]) and np.array_equal(u[2], step[0][2])
    by_filter: dict = {}
    for fid, v, w in seen["predict"]:
        by_filter.setdefault(fid, []).append((v, w))
    # in run order: the two ideal-input filters, then the two GPS-denied ones; the ideal pair's twists identical
    seqs = list(by_filter.values())
    assert len(seqs) == 4
    for a, b in ((seqs[0], seqs[1]), (seqs[2], seqs[3])):
        assert len(a) == len(b) == res["steps"]
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(seqs[0], seqs[1]))
    # the two INSs read the same IMU samples, which are the ones the imu model propagates with
    steps: dict = {}
    for iid, t, acc, gyro in seen["ins_steps"]:
        steps.setdefault(iid, []).append((t, acc, gyro))
    a, b = steps.values()
    assert len(a) == len(b) > 0
    assert all(x[0] == y[0] and np.array_equal(x[1], y[1]) and np.array_equal(x[2], y[2]) for x, y in zip(a, b))
    s = seen["imu"][0]
    assert all(si is s for si in seen["imu"])
    j = [int(round(t * spec.imu_rate_hz)) for t, _, _ in a]
    assert np.array_equal(np.stack([x[1] for x in a]), s.acc[j]) and np.array_equal(np.stack([x[2] for x in a]), s.gyro[j])
    # the twist model on the paper's input is the filter study's filter on the same draws
    paper = mc.run_cell(mc.CellSpec("SLS", "single-low", 6, 11, duration=2.0, filters=("tie",)))
    assert np.array_equal(paper["per_iteration"]["tie"]["rmse"], res["per_iteration"]["twist/ideal"]["rmse"])
    assert np.array_equal(paper["per_iteration"]["tie"]["nees"], res["per_iteration"]["twist/ideal"]["nees"])


def test_propagation_models_track_the_truth():
    """A perfect-ish map (single-low) over 4 s: every model stays within a few cm and a degree of
    the truth and mostly within its 3 sigma; the GPS-denied INS's velocity stays within tens of
    cm/s of the truth, the twist-bias model's loop keeping it lower than the plain twist's."""
    res = mc.run_cell(_prop_spec(duration=4.0, iterations=8))
    rec = mc.propagation_record(res)
    for label, d in res["per_iteration"].items():
        assert np.all(d["rmse"] < 0.12), (label, d["rmse"])
        assert np.median(d["rmse"]) < 0.06, label
        assert np.all(d["yaw_rmse_deg"] < 2.0), label
        assert np.mean(d["within_3sigma"]) > 0.5, label
        assert not np.any(d["diverged"])
    s = rec["summary"]
    # the ideal input is truth + 5 cm/s per axis (8.7 cm/s as a vector) and 0.5 deg/s per axis
    assert s["twist/ideal"]["twist_v_rms"] == pytest.approx(0.05 * np.sqrt(3), rel=0.1)
    assert s["twist/ideal"]["twist_w_rms_deg"] == pytest.approx(0.5 * np.sqrt(3), rel=0.1)
    assert 0.005 < s["twist-bias/gps-denied"]["twist_v_rms"] < 0.3
    assert s["twist-bias/gps-denied"]["ins_fused"] > 0.9 * 8 * res["steps"]
    lo, hi = rec["nees_band_95"]
    assert lo < 6 < hi


def _circle():
    from link.fakevehicle.scenario import load_scenario

    return load_scenario("3dc")


def test_imu_simulator_integrates_back_to_the_trajectory():
    """Strapdown integration of the simulated IMU (the INS without vision, started at the truth
    with the true biases) returns to the 3DC trajectory: within 1 mm over 3 s when the noise is
    negligible (gravity, frames, specific force), within its noise with the datasheet's; the
    sample noise and the bias walk have the datasheet's statistics."""
    from estimator.frames import map_to_ned
    from estimator.imu import ICM42688P, ImuNoise
    from estimator.imusim import BatchIns, simulate_imu

    sc = _circle()
    T_nm = map_to_ned()
    R_nm = T_nm[:3, :3]
    dur = 3.0

    def integrate(noise, B, seed):
        imu = simulate_imu(sc.trajectory, 30.0, 200.0, B, np.random.default_rng(seed), noise, bias_scale=1.0)
        T0 = sc.trajectory.pose(np.array([0.0]))[0]
        v0, _ = sc.trajectory.twist(np.array([0.0]))
        C0 = R_nm @ T0[:3, :3].T
        p0 = R_nm @ mc._position(T0)
        ins = BatchIns(0.0, imu.acc[0], imu.gyro[0], p0, C0 @ v0[0], C0, imu.b_a[0], imu.b_g[0], np.eye(15),
                       np.zeros(15), np.zeros(15), 0.01, 0.01, 5.0, 1.0)
        n = int(dur * 200)
        for j in range(1, n + 1):
            ins.step(imu.t[j], imu.acc[j], imu.gyro[j])
        T1 = sc.trajectory.pose(np.array([imu.t[n]]))[0]
        return imu, ins.p - R_nm @ mc._position(T1), ins.C - R_nm @ T1[:3, :3].T

    tiny = ImuNoise(gyro_noise=1e-12, accel_noise=1e-12, gyro_bias_walk=1e-12, accel_bias_walk=1e-12)
    _, dp, dC = integrate(tiny, 2, 1)
    assert np.abs(dp).max() < 1e-3 and np.abs(dC).max() < 1e-4
    imu, dp, _ = integrate(ICM42688P, 8, 2)
    # white accel 6.9e-4 m/s^2/sqrt(Hz), gyro 4.9e-5 rad/s/sqrt(Hz), bias walks: a few mm in 3 s
    assert np.linalg.norm(dp, axis=1).max() < 0.03
    sg, sa = ICM42688P.sample_std(200.0)
    white_a = imu.acc - imu.f_true[:, None] - imu.b_a
    white_g = imu.gyro - imu.w_true[:, None] - imu.b_g
    assert white_a.std() == pytest.approx(sa, rel=0.03) and white_g.std() == pytest.approx(sg, rel=0.03)
    assert np.diff(imu.b_g, axis=0).std() == pytest.approx(ICM42688P.gyro_bias_walk * np.sqrt(1 / 200), rel=0.03)
    # at rest and level the accelerometer reads -g on body z (FRD)
    hover = type("Hover", (), {"pose": lambda self, t: np.broadcast_to(np.diag([1.0, -1.0, -1.0, 1.0]),
                                                                       (len(t), 4, 4)).copy(),
                               "twist": lambda self, t: (np.zeros((len(t), 3)), np.zeros((len(t), 3)))})()
    still = simulate_imu(hover, 1.0, 100.0, 1, np.random.default_rng(0), tiny, bias_scale=0.0)
    assert np.allclose(still.acc[:, 0], [0.0, 0.0, -ICM42688P.gravity], atol=1e-6)


def test_batch_ins_is_the_fake_vehicles_ins():
    """estimator.imusim.BatchIns, set up by montecarlo.autopilot_ins, follows
    link.fakevehicle.ins.GpsDeniedIns on the same IMU samples and the same vision to 1e-9."""
    from estimator.frames import map_to_ned
    from estimator.imusim import SimulatedImu
    from link.fakevehicle.ins import GpsDeniedIns

    sc = _circle()
    T_nm = map_to_ned()
    ref = GpsDeniedIns(sc.trajectory, 10.0, T_nm, seed=4)
    for k in range(1, 61):                  # its noise draws depend on how it is advanced: as below
        ref.advance_to(k / 30)
    raw = ref.imu_since(-1.0)
    t = np.array([r[0] for r in raw])
    acc, gyro = np.stack([r[1] for r in raw])[:, None], np.stack([r[2] for r in raw])[:, None]
    s0 = GpsDeniedIns(sc.trajectory, 10.0, T_nm, seed=4).state()
    imu = SimulatedImu(t, acc, gyro, np.zeros_like(acc), np.broadcast_to(s0["b_g"], acc.shape), acc[:, 0], gyro[:, 0])
    ref = GpsDeniedIns(sc.trajectory, 10.0, T_nm, seed=4)
    v0, _ = sc.trajectory.twist(np.array([0.0]))
    ins = mc.autopilot_ins(ref.opt, imu, T_nm, sc.trajectory.pose(np.array([0.0]))[0], v0[0], np.zeros((1, 3)))
    ap = mc._Autopilot(ins, imu)
    rng = np.random.default_rng(0)
    for k in range(1, 61):
        tk = k / 30
        ref.advance_to(tk)
        ap.advance_to(tk)
        st = ref.state()
        assert ins.t == st["t"]
        pos = st["position_ned"] + rng.normal(scale=0.02, size=3)
        rpy = st["rpy"] + [0.0, 0.0, rng.normal(scale=0.02)]
        cov = np.diag(rng.uniform(1e-5, 1e-3, 6))
        r = ref.fuse_vision(st["t"], pos, rpy, cov)
        ok = ins.fuse_vision(pos[None], rpy[None, 2], cov[None])
        assert (r == "fused") == bool(ok[0])
    st = ref.state()
    assert np.abs(st["position_ned"] - ins.p[0]).max() < 1e-9 and np.abs(st["velocity_ned"] - ins.v[0]).max() < 1e-9
    assert np.abs(st["C_nb"] - ins.C[0]).max() < 1e-9 and np.abs(st["P"] - ins.P[0]).max() < 1e-9
    v, w = ins.body_twist()
    assert np.allclose(w[0], st["rates"], atol=1e-12)
    assert np.allclose(v[0], st["C_nb"].T @ st["velocity_ned"], atol=1e-9)


def test_propagation_cli_writes_tables_and_figures_and_repeats(tmp_path, capsys):
    out = tmp_path / "prop"
    argv = dict(propagation="all", experiment="SLS", scenario="single-low", iterations=3, duration=1, seed=2,
                workers=1)
    assert mc.run(_args(out, **argv)) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema"] == mc.SCHEMA_PROPAGATION and len(doc["cells"]) == 1
    c = doc["cells"][0]
    assert c["filter"] == "tie" and [r[0] for r in c["runs"]][-1] == "imu" and len(c["per_iteration"]) == 3
    for label, s in c["summary"].items():
        r = [it[label]["rmse"] for it in c["per_iteration"]]
        assert s["rmse"]["median"] == pytest.approx(np.median(r)) and 0 <= s["within_3sigma"] <= 1
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 3 * 5 and {r["twist_input"] for r in rows} == {"ideal", "gps-denied", ""}
    table = mc.propagation_markdown(doc)
    assert table.count("\n") == 2 + 5 and "| SLS | single-low | twist-bias | gps-denied | 3 |" in table
    for name in ("propagation_rmse.png", "propagation_yaw.png", "propagation_errors.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert mc.run(_args(tmp_path / "again", no_figures=True, **argv)) == 0
    again = json.loads((tmp_path / "again" / "results.json").read_text())
    strip = lambda d: [{k: v for k, v in c.items() if k != "elapsed_s"} for c in d["cells"]]  # noqa: E731
    assert strip(again) == strip(doc)
    capsys.readouterr()
    assert mc.run(_args(tmp_path / "bad", propagation="twist,gyro")) == 2
    assert "gyro" in capsys.readouterr().err
    assert mc.run(_args(tmp_path / "bad", propagation="imu", filters="ekf,tie")) == 2
    assert "one filter" in capsys.readouterr().err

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

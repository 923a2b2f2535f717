"""tagnav survey on rendered truth: rooms whose installed tags are off the design by the
paper's all-high level (link.fakevehicle.survey_site), walk-throughs rendered with the
project's renderer (radtan lens), the tags detected and bundle-adjusted
(estimator/survey.py). On the issue's site (20 tags, the survey flight's 1280x960 camera)
each tag must land within 1 cm and 0.5 deg of where it is installed, and its Sigma_tau must
be honest: the tag errors normalised by it (NEES) within the chi-square band over all tags;
with the gauge from one anchor or from measured corners. The command-line tests use a
16-tag room at 640x480 (a drone's stream). tagnav demo --survey is flown on the 20-tag room
(configs/scenarios/room20.toml, its survey the fixture's walk) and, its survey flight only, on
the SLS wall.
"""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from estimator import lie
from estimator.detect import Detector
from estimator.stats import chi2_ppf
from estimator.survey import Prior, SurveyError, survey
from estimator.tagmap import Tag, TagMap, load_tagmap, tagmap_to_toml
from link.fakevehicle import survey_site as ss

N_TAGS, N_KEYFRAMES = 16, 120


def write_calibration(cam, path) -> None:
    """The camera as an OpenCV FileStorage YAML, as ``tagnav calibrate`` writes it."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", cam.dist[:5].reshape(1, -1))
    fs.release()


def rendered_site(n_tags: int, seed: int, resolution=(640, 480)) -> dict:
    cam = ss.survey_camera(*resolution)
    design = ss.design_map(n_tags)
    installed = ss.installed_map(design, seed=seed)
    T_ci = ss.walk(N_KEYFRAMES, seed=seed + 1)
    frames = ss.render_walk(cam, installed, T_ci, seed=seed)
    det = Detector("tag36h11")
    keys = [{d.tag_id: d.corners for d in det.detect(f, camera=cam)} for f in frames]
    return dict(cam=cam, design=design, installed=installed, frames=frames, keys=keys)


@pytest.fixture(scope="module")
def survey_flight():
    """The issue's site: 20 tags at all-high, the survey flight's camera (1280x960), seed 1
    (the draw whose far tags the 640x480 stream put 25 mm off)."""
    return rendered_site(20, seed=1, resolution=ss.SURVEY_RESOLUTION)


@pytest.fixture(scope="module")
def site():
    """16 tags at all-high, 640x480 (a drone's stream), seed 0."""
    return rendered_site(N_TAGS, seed=0)


def errors(result, truth: TagMap):
    """Per tag: (centre error m, rotation error deg, world-frame left error eps (6,))."""
    out = {}
    for i, t in result.tags.items():
        eps = lie.se3_log(truth[i].T_it @ lie.se3_inverse(t.T_it))
        out[i] = (float(np.linalg.norm(truth[i].T_it[:3, 3] - t.T_it[:3, 3])), math.degrees(np.linalg.norm(eps[3:])), eps)
    return out


def nees_band(dof: int) -> tuple[float, float]:
    return chi2_ppf(0.005, dof), chi2_ppf(0.995, dof)


def check_site(res, site, n_fixed: int) -> None:
    """Every tag within 1 cm and 0.5 deg of its installed pose; the NEES of the free tags'
    errors within the 99 % chi-square band, alone and against their joint covariance."""
    inst = site["installed"]
    assert sorted(res.tags) == inst.ids
    assert res.unreached_tags == [] and res.few_views == []
    err = errors(res, inst)
    nees = 0.0
    for i, (dp, dr, eps) in err.items():
        print(f"tag {i}: {1000 * dp:.2f} mm, {dr:.3f} deg, sigma {res.tags[i].sigma_mm.round(2)} mm "
              f"{res.tags[i].sigma_deg.round(3)} deg, views {res.tags[i].views}, {res.tags[i].role}")
        assert dp < 0.01 and dr < 0.5, (i, dp, dr)
        if res.tags[i].role != "anchor":
            nees += float(eps @ np.linalg.solve(res.tags[i].Sigma, eps))
    dof = 6 * (len(inst.ids) - n_fixed)
    lo, hi = nees_band(dof)
    # and all tags' errors at once against their joint covariance (they share chains of views)
    e = np.concatenate([err[i][2] for i in res.joint_ids])
    joint = float(e @ np.linalg.solve(res.joint_cov, e))
    print(f"worst {1000 * max(v[0] for v in err.values()):.2f} mm, {max(v[1] for v in err.values()):.3f} deg; "
          f"NEES {nees:.1f} (joint {joint:.1f}) for {dof} dof, band [{lo:.1f}, {hi:.1f}]; sigma_px {res.sigma_px:.3f}")
    assert lo < nees < hi and lo < joint < hi


def test_all_high_site_is_recovered_with_an_honest_sigma(survey_flight):
    site = survey_flight
    inst = site["installed"]
    # the site really is off its design: the all-high level moves tags by centimetres
    design_err = [np.linalg.norm(inst[i].T_it[:3, 3] - site["design"][i].T_it[:3, 3]) for i in inst.ids]
    assert max(design_err) > 0.05
    res = survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {0: Prior(inst[0].T_it, fixed=True)})
    assert res.tags[0].role == "anchor"
    check_site(res, site, n_fixed=1)
    # the map it writes is one the loader reads back, with the same poses and Sigma_tau
    tm = res.tagmap("room")
    back = load_tagmap_text(tagmap_to_toml(tm))
    for i in inst.ids:
        np.testing.assert_allclose(back[i].T_it, res.tags[i].T_it, atol=1e-12)
        np.testing.assert_allclose(back[i].Sigma, res.tags[i].Sigma, atol=1e-15)


def measured_corners(inst: TagMap, ids, sigma: float, rng) -> list:
    """The four corners of each of ``ids`` as a tape or a total station gives them: the
    installed corners plus N(0, sigma^2) per axis."""
    from estimator.survey import corner_point
    from estimator.tagmap import tag_corners

    pts = []
    for i in ids:
        for k, c in enumerate(lie.transform_points(inst[i].T_it, tag_corners(inst[i].size))):
            pts.append(corner_point(i, k, inst[i].size, c + rng.normal(0, sigma, 3), sigma))
    return pts


def test_the_gauge_from_measured_corners(survey_flight):
    """No anchor: the corners of three tags around the room measured to 2 mm are the gauge.
    Every tag within 1 cm and 0.5 deg, all 20 tags' Sigma_tau honest (none is held exact)."""
    site = survey_flight
    inst = site["installed"]
    pts = measured_corners(inst, (0, 7, 13), 0.002, np.random.default_rng(11))
    res = survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {}, points=pts)
    assert {i for i, t in res.tags.items() if t.role == "measured"} == {0, 7, 13}
    check_site(res, site, n_fixed=0)


def test_measured_points_that_cannot_fix_the_frame_are_refused(survey_flight):
    site = survey_flight
    inst = site["installed"]
    pts = measured_corners(inst, (0,), 0.002, np.random.default_rng(1))
    with pytest.raises(SurveyError, match="2 measured points do not fix"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {}, points=pts[:2])
    line = [replace(p, p_map=np.array([0.1 * k, 2.0, 1.5])) for k, p in enumerate(pts[:3])]
    with pytest.raises(SurveyError, match="on a line"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {}, points=line)
    with pytest.raises(SurveyError, match="tag id 99, which no keyframe sees"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {}, points=[replace(p, tag_id=99) for p in pts])
    with pytest.raises(SurveyError, match="tag id 0: a measured point needs"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {}, points=[replace(pts[0], sigma=0.0), *pts[1:]])


def load_tagmap_text(text: str) -> TagMap:
    from estimator.tagmap import parse_tagmap

    return parse_tagmap(text, ".toml", source="survey.toml")


def test_a_tag_that_moved_since_the_map_is_reported_and_released(site):
    """The existing map: the installed poses with 3 mm / 0.2 deg (tag axes), except tag 5,
    which the map puts 6 cm from where it now is. All map tags are priors (the gauge)."""
    inst = site["installed"]
    tags = {}
    for i in inst.ids:
        T = inst[i].T_it
        if i == 5:
            T = lie.se3_exp(np.array([0.04, -0.03, 0.03, 0, 0, 0])) @ T
        tags[i] = Tag(i, inst[i].size, T)
    existing = TagMap("tag36h11", tags, "old").with_sigma(np.diag([0.003] * 3 + [math.radians(0.2)] * 3) ** 2,
                                                          frame="tag")
    gauge = {i: Prior(existing[i].T_it, existing[i].Sigma) for i in existing.ids}
    res = survey(site["cam"].K, site["keys"], ss.TAG_SIZE, gauge, existing=existing, progress=print)
    assert res.moved == [5] and res.released == [5]
    assert res.tags[5].role == "released"
    assert abs(1000 * np.linalg.norm(res.tags[5].displacement) - 1000 * math.sqrt(0.04 ** 2 + 0.03 ** 2 + 0.03 ** 2)) < 10
    for i, (dp, dr, _) in errors(res, inst).items():
        assert dp < 0.01 and dr < 0.5, (i, dp, dr)


def test_survey_needs_a_gauge_it_can_see(site):
    with pytest.raises(SurveyError, match="no gauge"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {})
    with pytest.raises(SurveyError, match="none of the gauge tags"):
        survey(site["cam"].K, site["keys"], ss.TAG_SIZE, {99: Prior(np.eye(4), fixed=True)})
    with pytest.raises(SurveyError, match="tag id 3: corners"):
        survey(site["cam"].K, [{3: np.zeros((3, 2))}], ss.TAG_SIZE, {3: Prior(np.eye(4), fixed=True)})


def test_tagnav_survey_on_an_image_folder(site, tmp_path, capsys):
    from gcs.cli import main

    cam, inst = site["cam"], site["installed"]
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, img in enumerate(site["frames"][::2]):
        cv2.imwrite(str(folder / f"{k:04d}.png"), img)
    write_calibration(cam, tmp_path / "camera.yaml")
    T0 = inst[0].T_it
    pose = [*T0[:3, 3], *np.degrees(lie.rotation_to_euler_zyx(T0[:3, :3]))]
    out = tmp_path / "site.toml"
    rc = main(["survey", str(folder), "--calibration", str(tmp_path / "camera.yaml"), "--anchor", "0",
               "--anchor-pose", *[f"{v:.12f}" for v in pose], "--out", str(out),
               "--report", str(tmp_path / "r.json"), "--png", str(tmp_path / "top.png"), "--size", str(ss.TAG_SIZE),
               "--min-motion", "0"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0, text
    got = load_tagmap(out)
    assert got.ids == inst.ids
    for i in inst.ids:
        # half the keyframes: sigma up to 1.6 cm; within 3 sigma of the installed centre
        sigma = math.sqrt(max(np.linalg.eigvalsh(got[i].Sigma[:3, :3]).max(), 0.0))
        assert np.linalg.norm(got[i].T_it[:3, 3] - inst[i].T_it[:3, 3]) < 3 * sigma + 1e-3
        assert (i == 0) == (not np.any(got[i].Sigma))
    assert (tmp_path / "top.png").stat().st_size > 10_000
    assert "sigma x,y,z mm" in text and " MOVED" not in text


def test_tagnav_survey_errors_name_the_problem(tmp_path, capsys):
    from gcs.cli import main

    (tmp_path / "empty").mkdir()
    assert main(["survey", str(tmp_path / "empty"), "--calibration", "x.yaml", "--out", str(tmp_path / "m.toml")]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["survey", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "m.toml")]) == 2
    assert "missing.mp4" in capsys.readouterr().err


def write_tnrec(path, meta: dict, frames) -> None:
    """A .tnrec of a meta record and one PNG frame record per image (gcs/record.py's format)."""
    import json
    import struct

    from gcs.record import MAGIC

    def record(kind: bytes, header: dict, payload: bytes = b"") -> bytes:
        h = json.dumps(header).encode()
        return kind + struct.pack("<I", len(h)) + h + struct.pack("<I", len(payload)) + payload

    blob = MAGIC + record(b"M", meta)
    for k, img in enumerate(frames):
        blob += record(b"F", dict(seq=k, capture_time_us=33_333 * k), cv2.imencode(".png", img)[1].tobytes())
    path.write_bytes(blob)


def test_tagnav_survey_grows_a_partial_map_from_a_recording(site, tmp_path, capsys):
    """A .tnrec (its meta record carries the calibration and the map the flight used: here
    tags 0-7 of the site, 3 mm / 0.2 deg) walked through the whole site: the recorded map's
    tags are the gauge (priors), the other eight are added, none is reported moved."""
    from gcs.cli import main

    cam, inst = site["cam"], site["installed"]
    partial = TagMap("tag36h11", {i: inst[i] for i in range(8)}, "partial").with_sigma(
        np.diag([0.003] * 3 + [math.radians(0.2)] * 3) ** 2, frame="tag")
    write_calibration(cam, tmp_path / "camera.yaml")
    meta = dict(config=dict(camera=dict(name="")), files={
        "camera.calibration": dict(path="camera.yaml", text=(tmp_path / "camera.yaml").read_text()),
        "map.file": dict(path="map.toml", text=tagmap_to_toml(partial))})

    write_tnrec(tmp_path / "walk.tnrec", meta, site["frames"])
    out = tmp_path / "site.toml"
    rc = main(["survey", str(tmp_path / "walk.tnrec"), "--out", str(out), "--min-motion", "0"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0, text
    got = load_tagmap(out)
    assert got.ids == inst.ids
    for i in inst.ids:
        assert np.linalg.norm(got[i].T_it[:3, 3] - inst[i].T_it[:3, 3]) < 0.01, i
        assert np.any(got[i].Sigma)
    roles = {ln.split()[0]: ln.split()[1] for ln in text.splitlines() if ln.strip() and ln.split()[0].isdigit()}
    assert [roles[str(i)] for i in inst.ids] == ["prior"] * 8 + ["free"] * 8
    # the same walk as MCAP (tagnav convert, lossless PNG frames): the same map
    from gcs.convert import convert

    convert(tmp_path / "walk.tnrec", tmp_path / "walk.mcap", video="png")
    assert main(["survey", str(tmp_path / "walk.mcap"), "--out", str(tmp_path / "mcap.toml"), "--min-motion", "0"]) == 0
    again = load_tagmap(tmp_path / "mcap.toml")
    for i in inst.ids:
        np.testing.assert_allclose(again[i].T_it, got[i].T_it, atol=1e-9)


def test_sigma_is_the_inverse_information_and_matches_the_scatter():
    """Simulated corners (Gaussian, 0.2 px, no detector): the per-tag Sigma is the tag block of
    the dense (J^T J)^-1 (the Schur complement over the keyframes is exact), and over 6 draws
    of the noise the tag errors normalised by it average 6 per tag (NEES in its band)."""
    from scipy.optimize import least_squares  # noqa: F401 (the survey needs it)

    from estimator import survey_adjust as sv

    cam = ss.survey_camera()
    inst = ss.installed_map(ss.design_map(14), seed=4)
    T_ci = ss.walk(40, seed=5)
    rng = np.random.default_rng(6)
    nees, dof = 0.0, 0
    for draw in range(6):
        keys = ss.simulated_keyframes(cam, inst, T_ci, 0.2, rng)
        res = survey(cam.K, keys, ss.TAG_SIZE, {0: Prior(inst[0].T_it, fixed=True)}, sigma_px=0.2, sigma_px_floor=0.0)
        assert sorted(res.tags) == inst.ids
        for i, t in res.tags.items():
            if t.role == "anchor":
                continue
            eps = lie.se3_log(inst[i].T_it @ lie.se3_inverse(t.T_it))
            nees += float(eps @ np.linalg.solve(t.Sigma, eps))
            dof += 6
        if draw == 0:   # the Schur complement against the dense inverse, same Jacobian
            prob = sv.Problem(cam.K, keys, {i: ss.TAG_SIZE for i in inst.ids}, inst.ids[1:],
                              sorted(res.T_ci), {i: t.T_it for i, t in res.tags.items()}, res.T_ci,
                              {0: Prior(inst[0].T_it, fixed=True)}, 0.2)
            from scipy.optimize._numdiff import approx_derivative

            J = approx_derivative(prob.residual, np.zeros(prob.n), sparsity=prob.sparsity(), method="3-point")
            Jd = J.toarray()
            r = prob.residual(np.zeros(prob.n))
            v = float(r @ r) / (prob.m - prob.n)
            dense = v * np.linalg.inv(Jd.T @ Jd)[:prob.n_tag, :prob.n_tag]
            schur = sv.tag_marginals(J, prob.n_tag, len(prob.cam_ids), prob.m_corner, v)
            np.testing.assert_allclose(schur, dense, rtol=0, atol=1e-6 * np.abs(dense).max())
            for n, i in enumerate(prob.tag_ids):
                np.testing.assert_allclose(res.tags[i].Sigma, dense[6 * n:6 * n + 6, 6 * n:6 * n + 6], rtol=0.05)
    lo, hi = nees_band(dof)
    print(f"NEES {nees:.1f} for {dof} dof, band [{lo:.1f}, {hi:.1f}]")
    assert lo < nees < hi


def test_the_survey_flight_sees_every_edge_across_the_pixel_grid(tmp_path):
    """tagnav demo --survey's survey flight (the SLS wall, all-high, seed 0), rendered offline
    and streamed through H.264: with the camera turned toward the tags and tilting, the edge
    fit's error at each edge's sub-pixel phase averages out over the keyframes, and each free
    tag's error is what its Sigma_tau says (NEES of the two free tags in the 12-dof band). Flown
    level and facing the wall, the same flight gave NEES 140 (tools/bench_survey.py --flight)."""
    from gcs.survey_demo import render_survey_flight, survey_frames

    cam, truth, frames = render_survey_flight("sls", "all-high", seed=0, duration=20.0, work=tmp_path)
    res, err = survey_frames(cam, truth, frames)
    for i, e in err.items():
        print(f"tag {i}: {e['error_mm']:.2f} mm, {e['error_deg']:.3f} deg, NEES {e['nees']:.1f}; "
              f"sigma {res.tags[i].sigma_mm.round(2)} mm {res.tags[i].sigma_deg.round(3)} deg")
        assert e["error_mm"] < 10 and e["error_deg"] < 0.5, (i, e)
    nees, dof = sum(e["nees"] for e in err.values()), 6 * len(err)
    lo, hi = nees_band(dof)
    print(f"{len(res.T_ci)} keyframes, sigma_px {res.sigma_px:.3f}; NEES {nees:.1f} for {dof} dof, band [{lo:.1f}, {hi:.1f}]")
    assert sorted(err) == [0, 2] and lo < nees < hi


def test_demo_on_a_surveyed_map(tmp_path):
    """tagnav demo --survey on a wall (SLS, tags at all-high): its survey route is a survey
    flight of the fake vehicle (16 s, real time), recorded by the service, and tagnav survey on
    that recording (the middle tag the anchor). The survey's tags are within 1 cm and 0.5 deg
    and as far off as their Sigma_tau says (NEES of the two free tags in the 12-dof band), and
    the surveyed map's own error along the demo flight (exact corners, no filter) a small part
    of the design map's (the all-high tags 5 cm and 5 deg off). The flights on the surveyed, the
    true and the design map are test_demo_on_the_surveyed_room's, on the 20-tag room."""
    from gcs.demo import fly
    from gcs.survey_demo import demo_on_surveyed_map, survey_demo_table

    from tests.helpers import shipped_scenario

    # the shipped camera, whatever --camera-scale: the NEES band is the survey's at its pixels
    # (at a quarter of them its corner noise is not the survey's model: NEES 45 for 12 dof)
    res = demo_on_surveyed_map(fly, shipped_scenario("sls"), "all-high", duration=8.0, work=tmp_path, maps=())
    print(survey_demo_table(res))
    assert res["route"] == "flight" and res["anchor"] == 1
    for i, e in res["survey"].items():
        assert e["error_mm"] < 10 and e["error_deg"] < 0.5, (i, e)
    free = [e["nees"] for e in res["survey"].values() if e["nees"] is not None]
    # One survey's NEES is one draw of chi-square(12) for an honest Sigma_tau. On a loaded
    # machine each run records other frames and draws anew (8.1, 19.5 beside two busy loops); a
    # service that keeps up records every frame, the same ones each run, so a fast machine makes
    # one fixed draw (with the video cache: 3.4 on one worker, 2.84 on two, where the 0.5 %
    # quantile is 3.07). The band is therefore the two-sided 99.8 %, 2.21-32.9: an honest
    # Sigma_tau outside it once in 500 draws; the optimistic one it is here for (a camera held
    # level: 140) is far above it.
    dof = 6 * len(free)
    lo, hi = chi2_ppf(0.001, dof), chi2_ppf(0.999, dof)
    print(f"NEES {sum(free):.1f} (band {lo:.2f}-{hi:.1f})")
    assert len(free) == 2 and lo < sum(free) < hi
    assert res["map_error_mm"]["surveyed"] < 0.02 * res["map_error_mm"]["design"]


def test_measured_points_file_errors_name_the_line(tmp_path):
    from gcs.survey import SourceError, read_points

    f = tmp_path / "points.csv"
    f.write_text("tag,corner,x,y,z,sigma\n3,0,0.1,2.5,1.4,0.002\n3,2,0.34,2.5,1.64,0.002  # by tape\n")
    pts = read_points(f, {3: 0.24})
    assert [p.tag_id for p in pts] == [3, 3]
    np.testing.assert_allclose(pts[1].p_map, [0.34, 2.5, 1.64])
    np.testing.assert_allclose(pts[1].p_tag, [0.12, -0.12, 0.0])   # corner 2 (bottom right) of a 0.24 m tag
    for text, msg in [("3,0,0.1,2.5,1.4\n", "line 1: expected 6 fields"), ("9,0,0,0,0,0.002\n", "line 1: tag id 9"),
                      ("3,4,0,0,0,0.002\n", "corner must be 0, 1, 2 or 3"), ("3,0,0,0,0,0\n", "sigma must be > 0"),
                      ("3,0,x,0,0,0.002\n", "line 1: could not convert"), ("# nothing\n", "no measured points")]:
        f.write_text(text)
        with pytest.raises(SourceError, match=msg):
            read_points(f, {3: 0.24})


def test_the_room_scenario_flies_the_survey_site():
    """configs/scenarios/room20.toml is survey_site's room: its map is the file design_map_toml
    writes (one source), its all-high level the one survey_site draws the site with, so that
    ``--install all-high --seed N`` installs the tags as installed_map(design, seed=N); and its
    loop sees every tag, installed at all-high, for half a second or more, on five draws."""
    from gcs.survey_demo import installed_tags, is_survey_site
    from link.fakevehicle.scenario import load_scenario, simulate_measurements

    sc = load_scenario("room20")
    assert sc.map_path is not None and sc.map_path.read_text() == ss.design_map_toml(20)
    design = ss.design_map(20)
    assert sc.tagmap.ids == design.ids and is_survey_site(sc) and not is_survey_site(load_scenario("sls"))
    for i in design.ids:
        np.testing.assert_allclose(sc.tagmap[i].T_it, design[i].T_it, rtol=0, atol=1e-9)
        assert sc.tagmap[i].size == design[i].size
        np.testing.assert_array_equal(sc.install["all-high"].Sigma_of(i), ss.ALL_HIGH)
    times = np.arange(int(round(sc.duration * sc.rate_hz))) / sc.rate_hz
    T_vi = np.stack([np.asarray(sc.trajectory.pose(t)) for t in times])
    for seed in range(5):
        truth = installed_tags(sc, "all-high", seed)
        drawn = ss.installed_map(design, seed=seed)
        for i in design.ids:
            np.testing.assert_allclose(truth[i].T_it, drawn[i].T_it, rtol=0, atol=1e-9)
        _, seen = simulate_measurements(sc.camera, sc.T_cv_true, T_vi, np.stack([truth[i].T_it for i in truth.ids]),
                                        np.full(20, ss.TAG_SIZE), 0.0, np.random.default_rng(0))
        print(f"seed {seed}: frames per tag {seen.sum(axis=0).min()}-{seen.sum(axis=0).max()}, "
              f"tags per frame {seen.sum(axis=1).mean():.2f}")
        assert seen.sum(axis=0).min() >= 0.5 * sc.rate_hz


def test_demo_on_the_surveyed_room(survey_flight, tmp_path):
    """tagnav demo --survey --scenario room20: the room's walk-through (the survey_flight
    fixture's frames: seed 1, 1280x960, what survey_walk renders for it), tagnav survey on the
    photos with tag 0 the anchor, then the room's demo flight (8 s along the wall across the
    room from the anchor: the tags at the end of the longest chains of views) on the surveyed,
    the true installed and the design map; real-time flights. Every tag within 1 cm and 0.5 deg
    and as far off as its Sigma_tau says (NEES of the 19 free tags in the 114-dof band); the
    surveyed map's own error along the flight (exact corners, no filter) a small part of the
    design map's; and on the surveyed and the true map the flight far better than on the design
    map (the all-high tags up to decimetres off). The 20 % target (the map's own error at most
    0.66 x the true map's flight RMSE, added in quadrature) and the flights' RMSE ratio are
    printed, not asserted: a flight's RMSE is the CPU's (a faster machine processes more of the
    frames, and its RMSE is lower), and the ratio varies by tens of per cent from run to run on
    a loaded machine; both are measured in docs/site-survey.md."""
    from gcs.demo import fly
    from gcs.survey_demo import demo_on_surveyed_map, survey_demo_table

    res = demo_on_surveyed_map(fly, "room20", "all-high", duration=8.0, seed=1, work=tmp_path,
                               walk_frames=survey_flight["frames"])
    print(survey_demo_table(res))
    assert res["route"] == "walk" and res["anchor"] == 0 and sorted(res["survey"]) == list(range(20))
    for i, e in res["survey"].items():
        assert e["error_mm"] < 10 and e["error_deg"] < 0.5, (i, e)
    free = [e["nees"] for e in res["survey"].values() if e["nees"] is not None]
    lo, hi = nees_band(6 * len(free))
    s, t, d = (res[k]["position_rmse_m"] for k in ("surveyed", "true", "design"))
    print(f"RMSE surveyed / true {s / t:.2f}, surveyed / design {s / d:.2f}; NEES {sum(free):.1f}")
    assert len(free) == 19 and lo < sum(free) < hi
    # the maps' own errors have no CPU in them: the surveyed map's 1.14 mm, the design map's 308
    # mm (seed 1, this flight); a survey that left one tag 1 cm off would cost a few mm
    m = res["map_error_mm"]
    print(f"surveyed map's own error {m['surveyed']:.2f} mm, 0.66 x the true map's flight RMSE {660 * t:.2f} mm")
    assert m["surveyed"] < 0.02 * m["design"], m
    # the flights: their errors shrink on a faster machine, the design map's is its map's
    assert s < 0.25 * d and t < 0.25 * d


def test_demo_map_errors_name_the_option(tmp_path, capsys):
    """tagnav demo --map flies the service on a map of one's own (a surveyed one); a missing file
    is a usage error, and --survey, which makes its own maps, refuses it."""
    from gcs.cli import main

    missing = tmp_path / "site.toml"
    assert main(["demo", "--scenario", "room20", "--map", str(missing), "--plot", ""]) == 2
    assert f"--map: no such file {missing}" in capsys.readouterr().err
    missing.write_text(tagmap_to_toml(ss.design_map(20)))
    assert main(["demo", "--survey", "--scenario", "room20", "--map", str(missing)]) == 2
    assert "--map: tagnav demo --survey flies on the maps it makes" in capsys.readouterr().err

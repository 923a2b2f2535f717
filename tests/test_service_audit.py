"""The live audit's feed beside the service (gcs/service_audit.py): which frames the audit gets
at ``audit.rate_hz`` and the prediction segments the frames left out pass on, on the core the
service builds from the shipped config."""
from __future__ import annotations

from estimator.core import COASTING, INITIALIZING, TRACKING, FrameResult
from gcs.assembly import build_audit, build_core, core_values, load_cameras, load_map
from gcs.config import load_config
from gcs.service_audit import AuditFeed


def _feed():
    cfg = load_config()
    core = build_core(core_values(cfg), load_cameras(cfg), load_map(cfg), wait_for_link=True)
    audit = build_audit(cfg, core)
    assert audit is not None
    return AuditFeed(audit, rate_hz=3.0, on_error=lambda msg: None, publish=lambda payload: None), core


def _frame(k: int, state=TRACKING, stale: bool = False) -> FrameResult:
    return FrameResult(seq=k, capture_time_us=1_000_000 + k * 33_333, state=state, estimate=None, pose=None,
                       detections=[], stale_telemetry=stale)


def test_the_audit_gets_three_frames_a_second_with_the_segments_of_those_left_out():
    feed, core = _feed()
    fed = []
    for k in range(31):                        # one second at 30 fps, one segment a frame
        core.last_segments = [(0.0333, k, 0)]
        feed.feed(_frame(k), core)
        while not feed._q.empty():
            fed.append((k, feed._q.get_nowait()))
    assert [k for k, _ in fed] == [0, 8, 16, 24]          # 0.75 / rate_hz = 0.25 s apart at least
    for (k0, _), (k1, item) in zip(fed, fed[1:]):
        assert [s[1] for s in item.segments] == list(range(k0 + 1, k1 + 1))   # nothing lost between
    assert feed.dropped == 0


def test_stale_telemetry_and_a_gap_restart_the_audit_window():
    feed, core = _feed()
    core.last_segments = [(0.0333, 0, 0)]
    feed.feed(_frame(0), core)
    feed.feed(_frame(1, stale=True), core)          # always fed: the audit starts a new window
    feed.feed(_frame(2, state=INITIALIZING), core)  # not fed, and what was pending is dropped
    feed.feed(_frame(3, state=COASTING), core)
    items = [feed._q.get_nowait() for _ in range(feed._q.qsize())]
    assert [i.stale_telemetry for i in items] == [False, True]
    assert feed.status()["frames_skipped"] == 0 and feed.status()["runs"] == 0

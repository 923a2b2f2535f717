"""H.264 streams without key frames after the first (intra refresh): where decoding may restart.

Many drone and FPV encoders (x264's ``intra-refresh``, GStreamer's ``x264enc intra-refresh=true``,
most hardware encoders' low-latency modes) send one IDR and then sweep a column of intra blocks
across the picture, marking where each sweep starts with a recovery point SEI. A receiver that
restarts only at an IDR never decodes such a stream again after a lost datagram, nor at all when it
joins mid-stream (a service restarted in flight). Real libx264 through PyAV, real UDP on loopback.
"""
from __future__ import annotations

import time
from fractions import Fraction

import numpy as np

from link.fakevehicle.streamer import H264Streamer, capture_us_to_pts, split_annexb
from link.video import open_video
from link.video.rtp import recovery_frame_cnt, restart_point
from tests.helpers import emulation_prevention, free_port, now_us
from tests.helpers import scene as support_scene

W, H, GOP = 320, 240, 15


def scene(i: int) -> np.ndarray:
    return support_scene(i, W, H)


def _encode(n: int, params: str) -> list[bytes]:
    import av

    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "yuv420p"
    ctx.time_base, ctx.framerate, ctx.gop_size, ctx.max_b_frames = Fraction(1, 90000), Fraction(30), GOP, 0
    ctx.options = {"preset": "ultrafast", "tune": "zerolatency", "x264-params": params}
    ctx.open()
    out = []
    for i in range(n):
        f = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
        f.pts = 3000 * i
        out += [bytes(p) for p in ctx.encode(f)]
    return out + [bytes(p) for p in ctx.encode(None)]


def test_restart_points_of_an_intra_refresh_stream_are_its_recovery_point_seis():
    units = _encode(4 * GOP, "intra-refresh=1")
    points = {k: restart_point(u) for k, u in enumerate(units) if restart_point(u) is not None}
    assert points[0] == 0                                   # the one IDR
    assert sorted(points) == [0, GOP, 2 * GOP, 3 * GOP], points
    assert all(0 < points[k] <= GOP for k in points if k), points
    # a unit that lost its first slice (x264's sliced threads cut a frame into several; the SEI
    # and the later slices kept) is no restart point: decoding there would conceal the lost rows
    nals = split_annexb(units[GOP])
    kinds = [n[0] & 0x1F for n in nals]
    assert kinds.count(1) >= 2, kinds
    first = kinds.index(1)
    assert restart_point(b"".join(b"\x00\x00\x00\x01" + n for k, n in enumerate(nals) if k != first)) is None
    # a stream with key frames: its IDRs only
    keyed = _encode(2 * GOP, "")
    assert {k for k, u in enumerate(keyed) if restart_point(u) is not None} == {0, GOP}


def test_the_recovery_point_is_read_past_emulation_prevention_and_other_messages():
    """An SEI NAL unit whose first message (user data, payloadType 5, 20 bytes with zeros that the
    encoder escaped as 00 00 03) comes before the recovery point (payloadType 6, cnt 14: ue 0001111)."""
    user = bytes(16) + b"\x00\x00\x00\x01"                 # uuid of zeros, then zeros again
    escaped = emulation_prevention(user)
    rec = bytes([0b00011110, 0b00000000])                  # ue(14) = 0001111, then flags, padded
    sei = bytes([0x06, 5, len(user)]) + escaped + bytes([6, len(rec)]) + rec + b"\x80"
    assert recovery_frame_cnt(sei) == 14
    assert recovery_frame_cnt(bytes([0x06, 5, 2, 1, 2, 0x80])) is None          # no recovery point
    assert recovery_frame_cnt(bytes([0x06, 6, 9, 0x1E])) is None                 # cut short: no answer


def _stream(first: int, n: int, st: H264Streamer, sent: dict, src=None, got=None, mute=()) -> None:
    t_next = time.monotonic()
    for i in range(first, first + n):
        st.muted = i in mute
        t = now_us()
        st.send(scene(i), t)
        sent[capture_us_to_pts(t) % (1 << 32)] = i
        if src is not None:
            f = src.latest(0.02)
            if f is not None:
                got.append(f)
        t_next += 1 / 30
        time.sleep(max(0.0, t_next - time.monotonic()))   # a camera's 30 fps
    st.muted = False


def _clean(f, sent: dict) -> int:
    i = sent[f.source_pts % (1 << 32)]
    err = np.abs(f.image.astype(int) - scene(i).astype(int)).mean()
    assert err < 4.0, f"frame {i}: mean abs error {err:.1f} grey levels (a concealed picture)"
    return i


def test_a_receiver_that_joins_an_intra_refresh_stream_late_and_loses_a_frame_decodes_again():
    """The source opens after the stream's only IDR has gone by, and later a whole frame is lost:
    both times decoding restarts at the next recovery point, and no frame is shown before its sweep
    has covered the picture (every shown frame equals the sent one)."""
    port, sent, got = free_port(), {}, []
    with H264Streamer(f"udp://127.0.0.1:{port}", W, H, container="rtp", gop=GOP, intra_refresh=True) as st:
        _stream(0, 20, st, sent)                      # nobody listens yet: the IDR is gone
        with open_video(f"rtp://127.0.0.1:{port}", max_age_ms=1e9) as src:
            _stream(20, 40, st, sent, src, got)
            joined = [_clean(f, sent) for f in got]
            c = src.counters()
            assert joined and min(joined) >= 2 * GOP, (joined, c)     # the first recovery point after 20 is 30
            assert c["recovery_points"] >= 1 and c["skipped"] >= 1, c
            got.clear()
            _stream(60, 60, st, sent, src, got, mute={70})
            after = [_clean(f, sent) for f in got]
            c = src.counters()
    assert c["gaps"] >= 1 and c["recovery_points"] >= 2, c
    assert any(i > 70 for i in after), (after, c)                       # decoding again after the loss
    assert not [i for i in after if 70 < i < 5 * GOP], (after, c)      # nothing before the next sweep is shown

"""Pre-encoded flights (link/fakevehicle/prerender.py): the same datagrams as the live camera,
frames at their capture times, and the content-addressed cache."""
from __future__ import annotations

import socket
from dataclasses import replace

import av
import numpy as np
import pytest

from link.fakevehicle.prerender import frame_plan, load_or_encode
from link.fakevehicle.scenario import load_scenario
from link.fakevehicle.streamer import PTS_HZ, CameraClock, H264Streamer, capture_us_to_pts
from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions


class _Receiver:
    """A UDP socket on loopback that keeps every datagram it gets."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"udp://127.0.0.1:{self.sock.getsockname()[1]}"

    def drain(self, idle_s: float = 0.3) -> list[bytes]:
        self.sock.settimeout(idle_s)
        out = []
        try:
            while True:
                out.append(self.sock.recv(65536))
        except TimeoutError:
            pass
        finally:
            self.sock.close()
        return out


def _images(n: int) -> list[np.ndarray]:
    sc = load_scenario("sls")
    fv = FakeVehicle(sc, VehicleOptions(duration=n / sc.rate_hz))
    return [fv.image(0, k / sc.rate_hz, fv.truth(k / sc.rate_hz)["T_vi"]) for k in range(n)], sc


@pytest.mark.parametrize("container", ["mpegts", "rtp"])
def test_preencoded_frames_are_the_live_streams_datagrams(container):
    imgs, sc = _images(40)
    h, w = imgs[0].shape[:2]
    # the flight's stamps: any increasing ones, not those the encoder got
    stamps = [4_000_000_000 + k * 33_333 + (k % 3) * 777 for k in range(len(imgs))]
    live_rx, pre_rx = _Receiver(), _Receiver()
    live = H264Streamer(live_rx.url, width=w, height=h, fps=sc.rate_hz, container=container, seed=7, gop=15)
    for img, t in zip(imgs, stamps, strict=True):
        live.send(img, t)
    live.close()
    enc = H264Streamer("udp://127.0.0.1:9", width=w, height=h, fps=sc.rate_hz, container=container, seed=1, gop=15)
    packets = [enc.encode(img, int(round(k / sc.rate_hz * 1e6))) for k, img in enumerate(imgs)]
    flush = enc.flush_encoded()
    pre = H264Streamer(pre_rx.url, width=w, height=h, fps=sc.rate_hz, container=container, seed=7, gop=15)
    for p, t in zip(packets, stamps, strict=True):
        pre.send_encoded(p, t)
    pre.close_encoded(flush)
    a, b = live_rx.drain(), pre_rx.drain()
    assert len(a) == live.datagrams_sent and len(b) == pre.datagrams_sent
    assert a == b
    assert (live.encoded_bytes, live.frames_sent) == (pre.encoded_bytes, pre.frames_sent)


def _decode_ts(datagrams: list[bytes]) -> list[tuple[int, np.ndarray]]:
    import io

    out = []
    with av.open(io.BytesIO(b"".join(datagrams)), format="mpegts") as c:
        for frame in c.decode(video=0):
            out.append((int(frame.pts), frame.to_ndarray(format="gray")))
    return out


def test_a_preencoded_flight_sends_the_live_paths_frames_at_their_capture_times():
    sc = load_scenario("sls")
    rx = _Receiver()
    opts = VehicleOptions(video_url=rx.url, mavlink_url="udpout:127.0.0.1:9", duration=2.0, preencode=True)
    fv = FakeVehicle(sc, opts)
    fv.start()
    try:
        assert fv.wait(timeout=30)
    finally:
        fv.stop()
    got = rx.drain()
    n = len(frame_plan(fv))
    assert fv.frames_sent == n == int(2.0 * sc.rate_hz) + 1
    assert fv.frame_times == [k / sc.rate_hz for k in range(n)]
    # the stamps: the vehicle clock at t0 + k / rate, whatever the sender's lateness
    stamps = [int(round((fv._t0 - fv._boot + t) * 1e6)) for t in fv.frame_times]
    frames = _decode_ts(got)
    assert [p for p, _ in frames] == [capture_us_to_pts(s) for s in stamps]
    # the live path for the same frames and stamps: a fresh vehicle's camera, encoded as it goes
    live_rx = _Receiver()
    twin = FakeVehicle(sc, replace(opts, video_url=live_rx.url))
    clock = CameraClock()
    live = H264Streamer(live_rx.url, width=sc.camera.width, height=sc.camera.height, fps=sc.rate_hz,
                        **twin.encoder_settings())
    for t, s in zip(fv.frame_times, stamps, strict=True):
        live.send(twin.image(0, t, twin.truth(t)["T_vi"]), clock.pts_time_us(s, s))
    live.close()
    assert live_rx.drain() == got
    # each stamp is rounded twice (s -> us -> ticks: at most 0.5 us = 0.045 tick, then 0.5 tick),
    # so a step is the exact 3000 ticks +- 1.09: 2999, 3000 or 3001
    steps = np.diff([p for p, _ in frames])
    assert np.all(np.abs(steps - PTS_HZ / sc.rate_hz) <= 1), steps
    assert abs(np.mean(steps) - PTS_HZ / sc.rate_hz) < 1


def test_the_plan_drops_what_live_drops_and_restarts_the_encoder_after_a_reboot(tmp_path):
    sc = load_scenario("sls")
    sc = replace(sc, faults=replace(sc.faults, video_dropouts=((0.5, 0.7),)))
    fv = FakeVehicle(sc, VehicleOptions(duration=2.0, reboots=(1.0,), reboot_silence_s=0.4))
    plan = frame_plan(fv)
    for f in plan:
        want = "fault" if 0.5 <= f.t < 0.7 else "reboot" if 1.0 <= f.t < 1.4 else None
        assert f.dropped == want, f
        assert f.segment == (1 if f.t >= 1.0 else 0)
    video, info = load_or_encode(fv, tmp_path)
    assert info["cache"] == "miss"
    assert [bool(p) for p in video.packets[0]] == [f.dropped is None for f in plan]
    # the first frame after the reboot's silence starts a new stream: an IDR
    first_after = next(i for i, f in enumerate(plan) if f.segment == 1 and f.dropped is None)
    assert video.packets[0][first_after][0].keyframe
    assert not video.packets[0][first_after + 1][0].keyframe
    # the camera on its own clock does not restart
    own = FakeVehicle(sc, VehicleOptions(duration=2.0, reboots=(1.0,), camera_pts_start_s=0.0))
    assert {f.segment for f in frame_plan(own)} == {0}


def test_the_cache_is_hit_by_the_same_flight_and_missed_by_another(tmp_path):
    sc = load_scenario("sls")
    fv = FakeVehicle(sc, VehicleOptions(duration=0.5))
    first, info = load_or_encode(fv, tmp_path)
    assert info["cache"] == "miss"
    again, info2 = load_or_encode(FakeVehicle(sc, VehicleOptions(duration=0.5)), tmp_path)
    assert info2["cache"] == "hit" and info2["key"] == info["key"]
    assert again.packets == first.packets and again.frames == first.frames
    for other in (VehicleOptions(duration=0.5, seed=1), VehicleOptions(duration=0.5, noise_sigma=3.0),
                  VehicleOptions(duration=0.6), VehicleOptions(duration=0.5, install_level="all-high")):
        _, i = load_or_encode(FakeVehicle(sc, other), tmp_path)
        assert i["cache"] == "miss" and i["key"] != info["key"], other
    # a damaged entry is encoded again, not read
    path = tmp_path / f"{info['key']}.tnvideo"
    path.write_bytes(path.read_bytes()[:100])
    video, i = load_or_encode(FakeVehicle(sc, VehicleOptions(duration=0.5)), tmp_path)
    assert i["cache"] == "miss" and video.packets == first.packets

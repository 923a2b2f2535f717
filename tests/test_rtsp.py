"""RTSP sources against the fake camera's RTSP server on loopback, and udp:// telling MPEG-TS from RTP.

The server (link/fakevehicle/rtsp.py) stamps RTP with the capture time plus a base of its own,
as a camera does; the source maps it onto the "vehicle clock" (this host's monotonic clock)."""
from __future__ import annotations

import contextlib
import re
import socket
import threading
import time

import numpy as np
import pytest

from gcs.config import ConfigError, load_config
from link.fakevehicle.rtsp import RTSPServer
from link.fakevehicle.streamer import H264Streamer, capture_us_to_pts
from link.video import open_video
from link.video.rtsp import digest_authorization, parse_challenges, sdp_controls, split_rtsp_uri, sprop_annexb
from tests.helpers import LocalClock, free_port, now_us, wait_for
from tests.helpers import scene as support_scene

W, H = 320, 240
TS_BASE = 0x9ABC_DEF0  # the camera's RTP timestamp at capture time 0: hours away from the vehicle clock


def scene(i: int) -> np.ndarray:
    return support_scene(i, W, H)


class Camera:
    """Frames at 30 fps into ``send(image, capture_us)``; ``sent``: RTP timestamp (32 bits) -> (index, capture µs)."""

    def __init__(self, send, ts_base: int = 0, frames: int = 130):
        self.send, self.ts_base, self.frames = send, ts_base, frames
        self.sent: dict[int, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_next = time.monotonic()
        for i in range(self.frames):
            if self._stop.is_set():
                return
            t = now_us()
            self.sent[(capture_us_to_pts(t) + self.ts_base) & 0xFFFFFFFF] = (i, t)
            self.send(scene(i), t)
            t_next += 1 / 30
            time.sleep(max(0.0, t_next - time.monotonic()))

    def __enter__(self) -> "Camera":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)


def take(src, n: int, timeout: float = 10.0) -> list:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        f = src.latest(0.2)
        if f is not None:
            got.append(f)
    return got


def assert_frames(got: list, cam: Camera, capture_bound_us: float | None) -> None:
    """Each frame is the image sent with its RTP timestamp; its capture time within the bound of the truth."""
    assert len(got) >= 10, f"only {len(got)} frames"
    for f in got:
        i, t = cam.sent[f.source_pts & 0xFFFFFFFF]
        err = np.abs(f.image.astype(int) - scene(i).astype(int)).mean()
        assert f.image.shape == (H, W) and err < 4.0, f"frame {i}: mean abs error {err:.1f} grey levels"
        if capture_bound_us is None:
            assert abs(f.capture_time_us - t) <= 6, (i, f.capture_time_us - t)  # the stream's own stamps
        else:
            # mapped: truth + the least capture-to-arrival delay seen (encoding, loopback), never earlier
            assert -20 <= f.capture_time_us - t <= capture_bound_us, (i, f.capture_time_us - t)


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_rtsp_frames_decoded_with_mapped_capture_time(transport):
    with RTSPServer(width=W, height=H, gop=10, rtp_ts_base=TS_BASE) as srv, \
            Camera(srv.send, TS_BASE) as cam:
        with open_video(f"{srv.url}?transport={transport}", clock=LocalClock(), max_age_ms=1e9) as src:
            got = take(src, 25)
            c = src.counters()
    assert c["transport"] == f"rtsp/{transport}" and c["video_error"] is None
    # UDP on a loaded machine may lose a datagram (the decoder resumes at the next key frame); TCP never
    assert transport == "udp" or c["corrupt"] == 0
    assert_frames(got, cam, capture_bound_us=300_000)


def test_rtsp_digest_authentication():
    with RTSPServer(width=W, height=H, gop=10, user="admin", password="s3cret") as srv, Camera(srv.send):
        url = srv.url.replace("rtsp://", "rtsp://admin:s3cret@")
        with open_video(f"{url}?transport=tcp", clock=LocalClock(), max_age_ms=1e9) as src:
            assert len(take(src, 3)) == 3
        with open_video(srv.url, rtsp_timeout=1.0) as src:
            assert wait_for(lambda: src.video_error is not None, timeout=8.0)
            assert "DESCRIBE answered 401 (give user:password@ in the URL)" in src.video_error, src.video_error
        with open_video(url.replace("s3cret", "guess"), rtsp_timeout=1.0) as src:
            assert wait_for(lambda: src.video_error is not None, timeout=8.0)
            assert "DESCRIBE answered 401" in src.video_error, src.video_error


def test_rtsp_digest_with_qop_is_taken_over_basic_and_the_password_never_goes_in_the_clear():
    """A camera as IP cameras answer: a Basic challenge, then a Digest one with qop="auth,auth-int",
    an opaque and a realm with a comma in it, in two WWW-Authenticate headers; the nonce count is
    checked. TagNav answers Digest with qop=auth on every request, never Basic."""
    with RTSPServer(width=W, height=H, gop=10, user="admin", password="s3cret", auth="digest-qop") as srv, \
            Camera(srv.send):
        url = srv.url.replace("rtsp://", "rtsp://admin:s3cret@")
        with open_video(f"{url}?transport=tcp", clock=LocalClock(), max_age_ms=1e9) as src:
            assert len(take(src, 3)) == 3, src.counters()
        sent = list(srv.authorizations)
    assert sent and all(a.startswith("Digest ") and "qop=auth," in a and 'realm="Camera 1, front"' in a
                        for a in sent), sent
    assert not any("s3cret" in a or a.startswith("Basic") for a in sent), sent
    ncs = [re.search(r"nc=([0-9a-f]{8})", a).group(1) for a in sent]
    assert ncs == [f"{k:08x}" for k in range(1, len(ncs) + 1)], ncs


def test_rtsp_basic_authentication_is_refused_unless_the_url_allows_it():
    with RTSPServer(width=W, height=H, gop=10, user="admin", password="s3cret", auth="basic") as srv, \
            Camera(srv.send):
        url = srv.url.replace("rtsp://", "rtsp://admin:s3cret@")
        with open_video(url, rtsp_timeout=1.0) as src:
            assert wait_for(lambda: src.video_error is not None, timeout=8.0)
            err = src.video_error
        assert srv.authorizations == [], "the password went out"
        assert "DESCRIBE: the camera asks for Basic authentication" in err and "?auth=basic" in err, err
        with open_video(f"{url}?transport=tcp&auth=basic", clock=LocalClock(), max_age_ms=1e9) as src:
            assert len(take(src, 3)) == 3, src.counters()
        assert srv.authorizations and all(a.startswith("Basic ") for a in srv.authorizations)
    with pytest.raises(ValueError, match="auth='plain', expected digest"):
        open_video("rtsp://cam/x?auth=plain")


def test_digest_challenges_and_answers_as_the_rfcs_write_them():
    ch = parse_challenges('Basic realm="cam", Digest realm="Cam, 2nd \\"floor\\"", nonce="n,1", '
                          'qop="auth,auth-int", opaque="o", algorithm=MD5, stale=FALSE')
    assert ch == [("basic", {"realm": "cam"}),
                  ("digest", {"realm": 'Cam, 2nd "floor"', "nonce": "n,1", "qop": "auth,auth-int", "opaque": "o",
                              "algorithm": "MD5", "stale": "FALSE"})]
    # RFC 2617 section 3.5 and RFC 7616 section 3.9.1: their responses
    a = digest_authorization(dict(realm="testrealm@host.com", qop="auth,auth-int",
                                  nonce="dcd98b7102dd2f0e8b11d0f600bfb0c093", opaque="5ccc069c403ebaf9f0171e9517f40e41"),
                             "Mufasa", "Circle Of Life", "GET", "/dir/index.html", 1, "0a4f113b")
    assert 'response="6629fae49393a05397450978507c4ef1"' in a and "qop=auth, nc=00000001" in a
    assert 'opaque="5ccc069c403ebaf9f0171e9517f40e41"' in a
    ch7616 = dict(realm="http-auth@example.org", qop="auth, auth-int", nonce="7ypf/xlj9XXwfDPEoM4URrv/xwf94BcCAzFZH4GiTo0v",
                  opaque="FQhe/qaU925kfnzjCev0ciny7QMkPqMAFRtzCUYo5tdS")
    for algorithm, response in (("MD5", "8ca523f5e9506fed4657c9700eebdbec"),
                                ("SHA-256", "753927fa0e85d155564e2e272a28d1802ca10daf4496794697cf8db5856cb6c1")):
        a = digest_authorization(dict(ch7616, algorithm=algorithm), "Mufasa", "Circle of Life", "GET",
                                 "/dir/index.html", 1, "f2/wE4q74E6zIJEtWaHKaf5wv/H5QzzpXusqGemxURZJ")
        assert f'response="{response}"' in a and f"algorithm={algorithm}" in a, a
    with pytest.raises(ValueError, match="Digest algorithm 'SHA-512-256'"):
        digest_authorization(dict(nonce="n", algorithm="SHA-512-256"), "u", "p", "GET", "/", 1, "c")


def test_rtsp_dead_or_hung_server_is_reported_not_hung():
    with open_video(f"rtsp://127.0.0.1:{free_port()}/video", rtsp_timeout=1.0) as src:
        assert wait_for(lambda: src.video_error is not None, timeout=8.0)
        err, c = src.video_error, src.counters()
    assert "cannot connect" in err and "refused" in err.lower(), err
    assert c["open_errors"] >= 1 and c["decoded"] == 0 and c["unusable"] == 1
    with RTSPServer(answer=False) as srv:  # accepts the connection, never answers
        with open_video(srv.url, rtsp_timeout=1.0) as src:
            assert wait_for(lambda: src.video_error is not None, timeout=8.0)
            err = src.video_error
    assert "no answer to OPTIONS within 1 s" in err, err
    web = b"HTTP/1.1 200 OK\r\nContent-Length: x\r\n\r\n<html>"
    assert "OPTIONS: not an RTSP response: 'HTTP/1.1 200 OK'" in answered_by(lambda req: web)
    hevc = "v=0\r\nm=video 0 RTP/AVP 98\r\na=rtpmap:98 H265/90000\r\n"
    err = answered_by(lambda req: f"RTSP/1.0 200 OK\r\nCSeq: {req['cseq']}\r\nContent-Length: "
                      f"{len(hevc) if req['method'] == 'DESCRIBE' else 0}\r\n\r\n"
                      f"{hevc if req['method'] == 'DESCRIBE' else ''}".encode())
    assert "only H.264 RTP is supported); the camera offers H265/90000" in err, err


def test_an_sdp_with_a_megabyte_of_sprop_parameter_sets_is_refused_at_once():
    """A hostile camera's DESCRIBE: 200 000 parameter sets in 1 MB (joined one by one, that kept
    open() at 100 % of a core for half a minute, reopened every second): refused, named."""
    sdp = ("v=0\r\nm=video 0 RTP/AVP 96\r\na=rtpmap:96 H264/90000\r\na=fmtp:96 packetization-mode=1;"
           "sprop-parameter-sets=" + ",".join(["Z0IA"] * 200_000) + "\r\n")

    def answer(req) -> bytes:
        body = sdp if req["method"] == "DESCRIBE" else ""
        return f"RTSP/1.0 200 OK\r\nCSeq: {req['cseq']}\r\nContent-Length: {len(body)}\r\n\r\n{body}".encode()

    err = answered_by(answer)
    assert "DESCRIBE: sprop-parameter-sets of 999999 characters in 200000 parts, above 8192" in err, err
    assert sprop_annexb(",".join(["Z0IA"] * 1600)) == b"\x00\x00\x00\x01\x67\x42\x00" * 1600
    with pytest.raises(ValueError, match="above 8192"):
        sprop_annexb("Z0IA," * 1700)


def answered_by(answer) -> str:
    """video_error of an rtsp:// source whose server answers each request with answer({method, cseq})."""
    lst = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = lst.accept()
            buf = b""
            while chunk := conn.recv(4096):
                buf += chunk
                while b"\r\n\r\n" in buf:
                    head, buf = buf.split(b"\r\n\r\n", 1)
                    lines = head.decode().split("\r\n")
                    cseq = next(v for k, _, v in (x.partition(":") for x in lines) if k.lower() == "cseq")
                    conn.sendall(answer(dict(method=lines[0].split()[0], cseq=cseq.strip())))

    threading.Thread(target=serve, daemon=True).start()
    with open_video(f"rtsp://127.0.0.1:{lst.getsockname()[1]}/video", rtsp_timeout=1.0) as src:
        assert wait_for(lambda: src.video_error is not None, timeout=8.0)
        err = src.video_error
    lst.close()
    return err


@pytest.mark.parametrize("container,transport", [("rtp", "rtp"), ("mpegts", "mpegts")])
def test_udp_tells_rtp_from_mpegts(container, transport):
    with open_video("udp://127.0.0.1:0", clock=LocalClock(), max_age_ms=1e9) as src:
        assert src.counters()["transport"] == "detecting"
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H, container=container, gop=10) as st, \
                Camera(st.send, frames=60) as cam:
            got = take(src, 12)
        c = src.counters()
    assert c["transport"] == transport and c["video_error"] is None
    if container == "mpegts":  # TS PTS: 33 bits, the table is keyed by 32
        got = [f.__class__(f.image, f.capture_time_us, f.seq, f.arrival_time, f.source_pts & 0xFFFFFFFF) for f in got]
    assert_frames(got, cam, capture_bound_us=None)


def test_rtsp_uri_config_and_sdp():
    assert split_rtsp_uri("rtsp://u:p@cam:8554/live/ch0?transport=tcp&ch=1") == \
        ("rtsp://cam:8554/live/ch0?ch=1", "tcp", ("cam", 8554), "u", "p")
    assert split_rtsp_uri("rtsp://10.0.0.2/s")[1:3] == ("udp", ("10.0.0.2", 554))
    assert split_rtsp_uri("rtsp://cam/s?auth=basic&ch=2")[0] == "rtsp://cam/s?ch=2"  # ours, not the camera's
    for bad, word in [("rtsp://cam:8554/x?transport=sctp", "udp or tcp"), ("rtsp:///x", "HOST")]:
        with pytest.raises(ValueError, match=word):
            open_video(bad)
    with pytest.raises(ValueError, match="'stream' cannot be used with RTSP"):
        open_video("rtsp://cam/x", timestamps="stream")
    assert open_video("rtsp://cam/x").timestamps == "mapped"
    with pytest.raises(ValueError, match="format='h265'"):
        open_video("udp://127.0.0.1:0?format=h265")
    sdp = ("v=0\r\na=control:*\r\nm=audio 0 RTP/AVP 0\r\na=control:a\r\nm=video 0 RTP/AVP 96\r\n"
           "a=control:trackID=1\r\n")
    assert sdp_controls(sdp, "rtsp://cam/x/") == ("rtsp://cam/x/", "rtsp://cam/x/trackID=1")
    assert sprop_annexb("Z0LAHtoFB+hAAAADAEAAAA8jxgyo,aM48gA==").startswith(b"\x00\x00\x00\x01\x67\x42")


def test_rtsp_config_defaults_to_mapped_and_refuses_stream(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[video]\nsource = "rtsp://127.0.0.1:8554/video"\n')
    assert load_config(p, check_files=False).video.timestamps == "mapped"
    p.write_text('[video]\nsource = "rtsp://127.0.0.1:8554/video"\ntimestamps = "stream"\n')
    with pytest.raises(ConfigError, match=r"c.toml: video.timestamps: .*'stream' cannot be used with RTSP"):
        load_config(p, check_files=False)
    p.write_text('[video]\nlatency_ms = 5\n[[camera]]\nname = "fwd"\nvideo = { source = "udp://127.0.0.1:5600" }\n'
                 '[[camera]]\nname = "ip"\nvideo = { source = "rtsp://127.0.0.1:8554/video" }\n')
    assert [c.video.timestamps for c in load_config(p, check_files=False).cameras] == ["stream", "mapped"]
    p.write_text('[video]\ntimestamps = "stream"\n[[camera]]\nname = "fwd"\nvideo = { source = "udp://127.0.0.1:5600" }\n'
                 '[[camera]]\nname = "ip"\nvideo = { source = "rtsp://127.0.0.1:8554/video" }\n')
    with pytest.raises(ConfigError, match=r"camera\[1\].video.timestamps: .*'stream' cannot be used with RTSP"):
        load_config(p, check_files=False)


def test_h264_frames_above_max_image_pixels_are_not_used():
    with open_video("rtp://127.0.0.1:0", max_image_pixels=W * H - 1, max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H, container="rtp", gop=10) as st, \
                Camera(st.send, frames=30):
            # each IDR's SPS is refused before decoding (the P frames after it wait for the next IDR)
            assert wait_for(lambda: src.counters()["oversize"] >= 2, timeout=10.0)
        c = src.counters()
    assert c["decoded"] == 0 and src.latest(0.0) is None
    assert re.fullmatch(rf"H\.264 stream rtp://127\.0\.0\.1:0 from 127\.0\.0\.1:\d+ SSRC 0x[0-9a-f]{{8}}: its SPS claims "
                        rf"{W}x{H} pixels, above max_image_pixels = {W * H - 1}: not decoded \(oversize\)",
                        c["video_error"]), c["video_error"]

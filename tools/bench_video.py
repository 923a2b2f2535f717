"""Video link on loopback: latency, hostile senders, unusable streams, camera clock mapping.

    python tools/bench_video.py [--frames 300] [--size 856x480] [--skip-latency]

The fake vehicle's streamer encodes textured frames at 30 fps; link.video decodes them. The
"vehicle clock" is this host's monotonic clock, so latency = frame.arrival_time - capture.
Tables:

1. capture -> decoded frame available, MPEG-TS and RTP (and RTP on ``udp://``, told from the
   datagrams); RTSP from the fake camera's server (link/fakevehicle/rtsp.py) over UDP and TCP
   interleaved, played by TagNav's client and, for comparison, by FFmpeg's RTSP demuxer with its
   low-latency options (frames identified by a code in the image);
2. the pinned stream under attack (random-SSRC flood, random datagrams, a second sender an
   hour ahead): frames delivered, frames at a wrong time (should be 0), datagrams dropped;
3. unusable video (H.265, MJPEG, garbage, undecodable H.264, an RTSP server that refuses or
   never answers): time until ``video_error``;
4. ``timestamps = "mapped"`` with the camera's PTS 3600 s ahead: capture error against truth;
5. bus images announcing 12000 x 12000: time to refuse one, memory growth over 100.
"""
from __future__ import annotations

import argparse
import random
import resource
import socket
import struct
import time

import numpy as np

from estimator.timebase import ns_to_us, us_to_ticks

from link.fakevehicle.rtsp import RTSPServer
from link.fakevehicle.streamer import H264Streamer
from link.video import ImageTooLarge, VideoFrame, open_video, pack_image, unpack_image


class LocalClock:
    def to_vehicle_us(self, local_monotonic_ns: int) -> int:
        return ns_to_us(local_monotonic_ns)


def scene(i: int, w: int, h: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    tex = np.kron(rng.integers(0, 255, (h // 8 + 2, (w + 1200) // 8 + 2)).astype(np.uint8), np.ones((8, 8), np.uint8))
    img = tex[:h, 3 * (i % 300): 3 * (i % 300) + w].copy()
    img[h // 4: h // 2, 100 + i % 300: 260 + i % 300] = 255
    return img


def now_us() -> int:
    return ns_to_us(time.monotonic_ns())


def rtp(seq: int, ts: int, ssrc: int, payload: bytes, pt: int = 96) -> bytes:
    return bytes((0x80, 0x80 | pt)) + struct.pack("!HII", seq & 0xFFFF, ts & 0xFFFFFFFF, ssrc) + payload


def run_latency(container: str, frames: int, w: int, h: int, scheme: str | None = None) -> dict:
    scheme = scheme or ("udp" if container == "mpegts" else "rtp")
    lat: list[float] = []
    with open_video(f"{scheme}://127.0.0.1:0") as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_port}", w, h, container=container) as st:
            t_next = time.monotonic()
            for i in range(frames):
                st.send(scene(i, w, h), now_us())
                f = src.latest(0.2)
                if f is not None and i > 0:
                    lat.append(f.arrival_time * 1e3 - f.capture_time_us / 1e3)
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
            kbps = st.bytes_sent * 8 / 1000 / (frames / 30)
    ms = np.array(lat)
    return dict(container=container, frames=frames, got=len(ms) + 1, p50=np.median(ms), p95=np.percentile(ms, 95),
                max=ms.max(), kbps=kbps, counters=src.counters())


CODE_BITS = 16


def coded(i: int, w: int, h: int) -> np.ndarray:
    """The scene with frame index i in 16 black/white 16x16 blocks along the top."""
    img = scene(i, w, h)
    for b in range(CODE_BITS):
        img[:16, 16 * b:16 * b + 16] = 255 if i >> b & 1 else 0
    return img


def code_of(img: np.ndarray) -> int:
    return sum(1 << b for b in range(CODE_BITS) if img[4:12, 16 * b + 4:16 * b + 12].mean() > 128)


class CodedCamera:
    """Coded frames at 30 fps into an RTSP server; ``capture[i]``: true capture time (monotonic µs)."""

    def __init__(self, srv: RTSPServer, w: int, h: int, frames: int):
        import threading

        self.srv, self.w, self.h, self.frames = srv, w, h, frames
        self.capture: dict[int, int] = {}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        t_next = time.monotonic()
        for i in range(self.frames):
            if self.done.is_set():
                break
            t = now_us()
            self.capture[i] = t
            self.srv.send(coded(i, self.w, self.h), t)
            t_next += 1 / 30
            time.sleep(max(0.0, t_next - time.monotonic()))
        self.done.set()


FFMPEG_LOW_LATENCY = {"fflags": "nobuffer", "flags": "low_delay", "max_delay": "0", "reorder_queue_size": "0",
                      "timeout": "2000000", "probesize": "32768", "analyzeduration": "0"}


def run_rtsp(client: str, transport: str, frames: int, w: int, h: int) -> dict:
    """Latency capture -> decoded frame of an RTSP stream, TagNav's client or FFmpeg's demuxer."""
    import av

    lat: list[float] = []
    first = None
    with RTSPServer(width=w, height=h) as srv:
        cam = CodedCamera(srv, w, h, frames + 60)
        t_open = time.monotonic()
        if client == "tagnav":
            with open_video(f"{srv.url}?transport={transport}", clock=LocalClock(), max_age_ms=1e9) as src:
                while not cam.done.is_set() and len(lat) < frames:
                    f = src.latest(0.2)
                    if f is None:
                        continue
                    first = first if first is not None else f.arrival_time - t_open
                    i = code_of(f.image)
                    if i in cam.capture:
                        lat.append(f.arrival_time * 1e3 - cam.capture[i] / 1e3)
                counters = src.counters()
        else:
            c = av.open(srv.url, options=dict(FFMPEG_LOW_LATENCY, rtsp_transport=transport), timeout=3.0)
            s = c.streams.video[0]
            s.thread_type = "SLICE"
            s.codec_context.thread_count = 1
            for frame in c.decode(s):
                t = time.monotonic()
                first = first if first is not None else t - t_open
                i = code_of(frame.to_ndarray(format="gray"))
                if i in cam.capture:
                    lat.append(t * 1e3 - cam.capture[i] / 1e3)
                if len(lat) >= frames or cam.done.is_set():
                    break
            c.close()
            counters = {}
        cam.done.set()
        cam.thread.join()
    ms = np.array(lat[30:])  # past the start (FFmpeg probes the stream first)
    return dict(name=f"rtsp {transport} ({client})", got=len(ms), first_s=first, p50=np.median(ms),
                p95=np.percentile(ms, 95), max=ms.max(), counters=counters)


def run_rtsp_dead(kind: str) -> dict:
    srv = RTSPServer(answer=False) if kind == "RTSP never answers" else None
    if srv is None:  # a port nobody listens on
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        url = f"rtsp://127.0.0.1:{probe.getsockname()[1]}/video"
        probe.close()
    else:
        url = srv.url
    with open_video(url) as src:
        t0 = time.monotonic()
        while src.video_error is None and time.monotonic() - t0 < 10.0:
            time.sleep(0.01)
        dt = time.monotonic() - t0 if src.video_error else None
        err = src.video_error or "(none)"
    if srv is not None:
        srv.close()
    return dict(kind=kind, seconds=dt, error=err)


def run_attack(name: str, container: str, frames: int, w: int, h: int) -> dict:
    scheme = "rtp" if container == "rtp" else "udp"
    got: list[VideoFrame] = []
    sent: dict[int, int] = {}
    rng = random.Random(1)
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with open_video(f"{scheme}://127.0.0.1:0", on_frame=got.append, clock=LocalClock(), max_age_ms=1e9) as src:
        dest = ("127.0.0.1", src.local_port)
        st = H264Streamer(f"udp://127.0.0.1:{dest[1]}", w, h, container=container, gop=15)
        other = H264Streamer(f"udp://127.0.0.1:{dest[1]}", w, h, container=container) if name == "second sender +1 h" \
            else None
        t_next = time.monotonic()
        for i in range(frames):
            t = now_us()
            st.send(scene(i, w, h), t)
            sent[t] = i
            if name == "60 random-SSRC/s":
                for _ in range(2):
                    st._sock.sendto(rtp(rng.randrange(1 << 16), rng.randrange(1 << 32), rng.randrange(1, 1 << 32),
                                        b"\x41" + rng.randbytes(100)), dest)
            elif name == "2000 random datagrams":
                for _ in range(2000 // frames + 1):
                    evil.sendto(rng.randbytes(rng.randrange(12, 1400)), dest)
            elif other is not None and i % 10 == 5:
                other.send(scene(i, w, h), t + 3600 * 1_000_000)
            t_next += 1 / 30
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.3)
        st.close()
        if other is not None:
            other.close()
    wrong = sum(1 for f in got if min(abs(s - f.capture_time_us) for s in sent) > 6)
    c = src.counters()
    return dict(name=name, container=container, frames=frames, got=len(got), wrong=wrong, foreign=c["foreign_packets"],
                future=c["frames_future"], refused=c["pts_refused"])


def unusable_datagrams(kind: str, w: int, h: int) -> tuple[str, list[bytes]]:
    import av
    import cv2

    rng = random.Random(2)
    if kind == "H.265 in MPEG-TS":
        out: list[bytes] = []

        class Sink:
            def write(self, b):
                out.append(bytes(b))
                return len(b)

        with av.open(Sink(), "w", format="mpegts") as c:
            s = c.add_stream("libx265", rate=30)
            s.width, s.height, s.pix_fmt = w, h, "yuv420p"
            s.codec_context.options = {"preset": "ultrafast", "x265-params": "log-level=none"}
            for i in range(30):
                fr = av.VideoFrame.from_ndarray(scene(i, w, h), format="gray").reformat(format="yuv420p")
                fr.pts = i
                for p in s.encode(fr):
                    c.mux(p)
        data = b"".join(out)
        data = data[: len(data) // 1316 * 1316]
        return "udp", [data[k:k + 1316] for k in range(0, len(data), 1316)]
    if kind == "MJPEG datagrams":
        return "udp", [cv2.imencode(".jpg", scene(i, w, h))[1].tobytes()[:60000] for i in range(30)]
    if kind == "RTP JPEG (pt 26)":
        jpg = cv2.imencode(".jpg", scene(0, w, h))[1].tobytes()
        return "rtp", [rtp(i, i * 3000, 7, bytes(8) + jpg[600:1800], pt=26) for i in range(30)]
    if kind == "garbage":
        return "rtp", [bytes((0x13,)) + rng.randbytes(800) for _ in range(30)]
    return "rtp", [rtp(i, i * 3000, 9, b"\x65" + rng.randbytes(900)) for i in range(30)]  # undecodable H.264


def run_unusable(kind: str, w: int, h: int) -> dict:
    scheme, datagrams = unusable_datagrams(kind, w, h)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with open_video(f"{scheme}://127.0.0.1:0") as src:
        dest = ("127.0.0.1", src.local_port)
        t0 = time.monotonic()
        k = 0
        while src.video_error is None and time.monotonic() - t0 < 5.0:
            sock.sendto(datagrams[k % len(datagrams)], dest)
            k += 1
            time.sleep(0.01)
        dt = time.monotonic() - t0 if src.video_error else None
        return dict(kind=kind, seconds=dt, error=src.video_error or "(none)")


def run_mapped(frames: int, w: int, h: int) -> dict:
    epoch = 3600 * 1_000_000
    got: list[VideoFrame] = []
    truth: dict[int, int] = {}
    with open_video("rtp://127.0.0.1:0", timestamps="mapped", clock=LocalClock(), on_frame=got.append,
                    max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_port}", w, h, container="rtp") as st:
            t_next = time.monotonic()
            for i in range(frames):
                t = now_us()
                st.send(scene(i, w, h), t + epoch)
                truth[us_to_ticks(t + epoch)] = t
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
            time.sleep(0.3)
    keys = np.array(sorted(truth))
    errs = []
    for f in got[30:]:
        if f.source_pts is None:
            continue
        k = keys[np.argmin(np.abs(keys - f.source_pts))]
        errs.append((f.capture_time_us - truth[int(k)]) / 1e3)
    err = np.array(errs)
    return dict(n=len(err), p50=np.median(err), p95=np.percentile(err, 95), min=err.min(), max=err.max(),
                clock_map=src.counters()["clock_map"])


def run_giant(n: int = 100) -> dict:
    data, _ = pack_image(np.zeros((16, 16), np.uint8), 5, 1)
    hdr, body = bytearray(data[:24]), bytearray(data[24:])
    struct.pack_into(">HH", body, body.find(b"\xff\xc0") + 5, 12000, 12000)
    struct.pack_into("<HH", hdr, 4, 12000, 12000)
    payload = bytes(hdr + body)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    refused = 0
    for _ in range(n):
        try:
            unpack_image(payload)
        except ImageTooLarge:
            refused += 1
    dt = (time.perf_counter() - t0) / n
    return dict(n=n, refused=refused, us=dt * 1e6, rss_mb=(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="856x480")
    ap.add_argument("--skip-latency", action="store_true")
    a = ap.parse_args()
    w, h = map(int, a.size.split("x"))
    if not a.skip_latency:
        print(f"{'container':10} {'frames':>6} {'decoded':>7} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7} {'kbit/s':>7}  corrupt/late/dropped")
        for c, scheme in (("mpegts", "udp"), ("rtp", "rtp"), ("rtp", "udp")):
            r = run_latency(c, a.frames, w, h, scheme)
            k = r["counters"]
            name = c if scheme != "udp" or c == "mpegts" else f"{c} (udp://)"
            print(f"{name:10} {r['frames']:6d} {k['decoded']:7d} {r['p50']:7.1f} {r['p95']:7.1f} {r['max']:7.1f} {r['kbps']:7.0f}"
                  f"  {k['corrupt']}/{k['late']}/{k['dropped']}  transport {k['transport']}")
        print()
        print(f"{'RTSP (client)':20} {'frames':>6} {'first frame s':>13} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7}"
              f"  corrupt/skipped")
        for client in ("tagnav", "ffmpeg"):
            for transport in ("udp", "tcp"):
                r = run_rtsp(client, transport, a.frames, w, h)
                k = r["counters"]
                extra = f"  {k['corrupt']}/{k['skipped']}" if k else ""
                print(f"{r['name']:20} {r['got']:6d} {r['first_s']:13.2f} {r['p50']:7.1f} {r['p95']:7.1f} {r['max']:7.1f}"
                      f"{extra}")
        print()
    n = min(a.frames, 150)
    print(f"{'attack':24} {'container':9} {'frames':>6} {'delivered':>9} {'wrong time':>10} {'foreign':>8} {'future':>6} {'refused':>7}")
    for name, cont in (("60 random-SSRC/s", "rtp"), ("2000 random datagrams", "rtp"), ("2000 random datagrams", "mpegts"),
                       ("second sender +1 h", "rtp"), ("second sender +1 h", "mpegts")):
        r = run_attack(name, cont, n, 320, 240)
        print(f"{name:24} {cont:9} {r['frames']:6d} {r['got']:9d} {r['wrong']:10d} {r['foreign']:8d} {r['future']:6d} {r['refused']:7d}")
    print()
    print(f"{'unusable input':20} {'reported after s':>16}  video_error")
    for kind in ("H.265 in MPEG-TS", "MJPEG datagrams", "RTP JPEG (pt 26)", "garbage", "undecodable H.264"):
        r = run_unusable(kind, 320, 240)
        s = "never" if r["seconds"] is None else f"{r['seconds']:.2f}"
        print(f"{kind:20} {s:>16}  {r['error'][:110]}")
    for kind in ("RTSP refused", "RTSP never answers"):
        r = run_rtsp_dead(kind)
        s = "never" if r["seconds"] is None else f"{r['seconds']:.2f}"
        print(f"{kind:20} {s:>16}  {r['error'][:110]}")
    print()
    r = run_mapped(n, 320, 240)
    print("timestamps=mapped, camera PTS = vehicle clock + 3600 s (RTP, 320x240), capture - truth:")
    print(f"  frames {r['n']}  p50 {r['p50']:.2f} ms  p95 {r['p95']:.2f} ms  min {r['min']:.2f} ms  max {r['max']:.2f} ms"
          f"  status clock_map {r['clock_map']}")
    print()
    r = run_giant()
    print(f"bus image announcing 12000x12000: {r['refused']}/{r['n']} refused, {r['us']:.1f} us each, "
          f"max RSS grew {r['rss_mb']:.1f} MB")


if __name__ == "__main__":
    main()

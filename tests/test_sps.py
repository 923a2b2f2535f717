"""A crafted H.264 SPS (a real stream whose SPS claims a huge picture): read before decoding
(link.video.sps), refused and named, and FFmpeg's max_pixels bounds the decoder itself."""
from __future__ import annotations

import socket
import time
from fractions import Fraction

import av
import numpy as np
import pytest

from estimator.timebase import s_to_us, us_to_ticks
from link.video import open_video
from link.video.source import _make_decoder
from link.video.sps import Bits, claimed_size, nal_units, rbsp, sps_size
from tests.helpers import emulation_prevention, wait_for

W, H = 64, 48
HUGE = (8192, 4096)   # 33.5 Mpixels, twice the default max_image_pixels


def encode(w: int = W, h: int = H, n: int = 6, profile: str = "baseline") -> list[bytes]:
    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.time_base = Fraction(1, 90_000)
    enc.options = {"profile": profile, "tune": "zerolatency", "preset": "ultrafast"}
    out = []
    for i in range(n):
        img = np.full((h, w), (40 * i) % 256, np.uint8)
        img[: h // 2, : w // 2] = 255 - img[0, 0]
        fr = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
        fr.pts = 3000 * i
        out += [bytes(p) for p in enc.encode(fr)]
    return out + [bytes(p) for p in enc.encode(None)]


def _bits(data: bytes) -> str:
    return "".join(f"{b:08b}" for b in data)


def _ue(v: int) -> str:
    n = (v + 1).bit_length()
    return "0" * (n - 1) + format(v + 1, "b")


def crafted_sps(sps: bytes, width: int, height: int) -> bytes:
    """A baseline SPS with its picture size replaced (every other field as it was)."""
    r = Bits(rbsp(sps))
    assert r.u(8) == 66   # baseline: no chroma / scaling fields before the size
    r.u(16)
    r.ue()
    r.ue()
    if r.ue() == 0:
        r.ue()
    r.ue()
    r.u(1)
    start = r.pos
    r.ue()
    r.ue()
    assert r.u(1) == 1 and r.u(1) == 1 and r.u(1) == 0   # frame_mbs_only, direct_8x8, no cropping (64x48)
    r.pos -= 3
    b = _bits(r.data)
    new = b[:start] + _ue(width // 16 - 1) + _ue(height // 16 - 1) + b[r.pos:].rstrip("0")
    new += "0" * (-len(new) % 8)
    return sps[:1] + emulation_prevention(bytes(int(new[i:i + 8], 2) for i in range(0, len(new), 8)))


def crafted_stream(size: tuple[int, int] = HUGE) -> list[bytes]:
    aus = encode()
    sps = next(n for n in nal_units(aus[0]) if n[0] & 0x1F == 7)
    assert crafted_sps(sps, W, H) == sps   # the crafting changes the size only
    return [aus[0].replace(sps, crafted_sps(sps, *size))] + aus[1:]


@pytest.mark.parametrize("w,h,profile", [(64, 48, "baseline"), (320, 240, "high"), (1920, 1080, "main"),
                                         (100, 70, "high")])
def test_the_size_read_from_an_encoders_sps_is_the_encoded_size(w, h, profile):
    assert claimed_size(encode(w, h, 1, profile)[0]) == (w, h)


def test_a_crafted_sps_claims_its_size_and_a_slice_claims_none():
    aus = crafted_stream()
    assert claimed_size(aus[0]) == HUGE and claimed_size(aus[1]) is None
    assert sps_size(next(n for n in nal_units(aus[0]) if n[0] & 0x1F == 7)) == HUGE
    with pytest.raises(ValueError, match="ends early"):
        sps_size(b"\x67\x42")


def _decode(decoder, aus: list[bytes]) -> tuple[list[tuple[int, int]], int]:
    sizes, errors = [], 0
    for au in aus:
        try:
            sizes += [(f.width, f.height) for f in decoder.decode(av.Packet(au))]
        except av.FFmpegError:
            errors += 1
    return sizes, errors


def test_the_decoders_max_pixels_refuses_a_larger_sps_before_decoding():
    good = encode()
    assert _decode(_make_decoder(av, W * H), good) == ([(W, H)] * len(good), 0)
    sizes, errors = _decode(_make_decoder(av, W * H - 1), good)
    assert sizes == [] and errors == len(good)
    sizes, errors = _decode(_make_decoder(av), crafted_stream())   # the default max_image_pixels
    assert sizes == [] and errors >= 1


def _send_rtp(sock: socket.socket, dest, aus: list[bytes], seq: int) -> int:
    """RTP single NAL unit packets (RFC 6184), stamped on the local monotonic clock."""
    for au in aus:
        ts = us_to_ticks(s_to_us(time.monotonic())) & 0xFFFFFFFF
        nals = nal_units(au)
        for k, nal in enumerate(nals):
            marker = 0x80 if k == len(nals) - 1 else 0
            sock.sendto(bytes((0x80, marker | 96)) + (seq & 0xFFFF).to_bytes(2, "big") + ts.to_bytes(4, "big")
                        + (0x1234).to_bytes(4, "big") + nal, dest)
            seq += 1
        time.sleep(0.03)
    return seq


def test_a_stream_whose_sps_claims_a_huge_picture_is_refused_and_named_over_udp():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    try:
        with open_video("rtp://127.0.0.1:0", max_age_ms=1e9) as src:
            dest = ("127.0.0.1", src.local_address[1])
            seq = 0
            for _ in range(3):
                seq = _send_rtp(tx, dest, crafted_stream(), seq)
                if wait_for(lambda: src.counters()["oversize"] > 0, 1.0):
                    break
            c = src.counters()
            assert c["oversize"] >= 1 and c["decoded"] == 0, c
            err = src.video_error or ""
            sender = tx.getsockname()
            assert err == (f"H.264 stream rtp://127.0.0.1:0 from {sender[0]}:{sender[1]} SSRC 0x00001234: its SPS "
                           f"claims {HUGE[0]}x{HUGE[1]} pixels, above max_image_pixels = 16777216: not decoded "
                           f"(oversize)"), err
            # the real stream that follows decodes
            for _ in range(3):
                seq = _send_rtp(tx, dest, encode(), seq)
                if wait_for(lambda: src.counters()["decoded"] > 0, 1.0):
                    break
            assert src.counters()["decoded"] > 0 and src.video_error is None, src.counters()
    finally:
        tx.close()


def test_a_file_whose_sps_claims_a_huge_picture_ends_named(tmp_path):
    path = tmp_path / "crafted.h264"
    path.write_bytes(b"".join(crafted_stream()))
    with open_video(f"file:{path}", realtime=False) as src:
        assert wait_for(lambda: src.state == "ended", 10.0), src.counters()
        c = src.counters()
    assert c["oversize"] == 1 and c["decoded"] == 0, c
    assert c["video_error"] == (f"file {path}: video of {HUGE[0]}x{HUGE[1]} pixels, above max_image_pixels = "
                                f"16777216: not decoded (oversize)")

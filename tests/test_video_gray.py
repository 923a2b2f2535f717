"""link.video.gray.to_gray: the same grey image as swscale, for frames FFmpeg really decoded."""
import io

import av
import numpy as np
import pytest

from link.video.gray import to_gray


def _decoded(pix_fmt: str, color_range: int | None, w: int = 856, h: int = 480, n: int = 12):
    """Frames of a libx264 stream of noise and moving squares, decoded by FFmpeg."""
    buf = io.BytesIO()
    out = av.open(buf, "w", format="mpegts")
    st = out.add_stream("libx264", rate=30)
    st.width, st.height, st.pix_fmt = w, h, pix_fmt
    if color_range is not None:
        st.codec_context.color_range = color_range
    rng = np.random.default_rng(1)
    for i in range(n):
        img = (rng.random((h, w, 3)) * 255).astype(np.uint8)
        img[50:200, 40 + 7 * i:190 + 7 * i] = 0
        img[250:400, 400:550] = 255
        for p in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            out.mux(p)
    for p in st.encode():
        out.mux(p)
    out.close()
    buf.seek(0)
    with av.open(buf) as inp:
        return list(inp.decode(video=0))


@pytest.mark.parametrize("pix_fmt,color_range", [("yuv420p", None), ("yuv420p", 1), ("yuvj420p", 2),
                                                 ("yuv444p", None)])
def test_to_gray_is_swscale_bit_for_bit(pix_fmt, color_range):
    frames = _decoded(pix_fmt, color_range)
    assert len(frames) == 12
    for f in frames:
        ref = f.to_ndarray(format="gray")
        got = to_gray(f)
        assert got.shape == (f.height, f.width) and got.dtype == np.uint8 and got.flags.c_contiguous
        assert np.array_equal(got, ref), f"{pix_fmt} range {f.color_range}: differs from swscale"


def test_limited_range_luma_is_stretched():
    # the stream is limited range: swscale (and so to_gray) maps luma 16 -> 0 and 235 -> 255
    f = _decoded("yuv420p", 1, n=2)[0]
    luma = np.frombuffer(f.planes[0], np.uint8).reshape(f.height, f.planes[0].line_size)[:, :f.width]
    g = to_gray(f)
    assert luma.min() <= 16 and g[luma <= 16].max() == 0
    assert luma.max() >= 235 and g[luma >= 235].min() == 255


def test_odd_width_frame():
    frames = _decoded("yuv420p", None, w=642, h=362, n=3)
    for f in frames:
        assert np.array_equal(to_gray(f), f.to_ndarray(format="gray"))

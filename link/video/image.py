"""Images on the bus: 24-byte header + body (docs/bus.md, topic ``video``).

``unpack_image`` refuses an image above ``max_pixels`` from the headers alone (ours and, for
JPEG, the frame header inside the JPEG), before anything is decoded or allocated: a peer on
the bus cannot make the service allocate a 12000 x 12000 frame.
"""
from __future__ import annotations

import struct

import numpy as np

MAX_IMAGE_PIXELS = 4096 * 4096


class ImageTooLarge(ValueError):
    """An image payload whose header announces more pixels than allowed."""


IMAGE_MAGIC = b"TNI1"
_IMAGE_HEADER = struct.Struct("<4sHHBBxxQI")  # magic, width, height, format, channels, capture_us, seq
FORMAT_RAW, FORMAT_JPEG = 0, 1


def pack_image(image: np.ndarray, capture_time_us: int, seq: int, jpeg_quality: int | None = 90) -> tuple[bytes, str]:
    """Frame -> (payload, encoding) for the ``video`` topic; JPEG unless jpeg_quality is None."""
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"pack_image: shape {image.shape} dtype {image.dtype}, expected uint8 (H, W) or (H, W, 3)")
    h, w = image.shape[:2]
    ch = 1 if image.ndim == 2 else 3
    if jpeg_quality is None:
        body, fmt, encoding = image.tobytes(), FORMAT_RAW, "application/octet-stream"
    else:
        import cv2

        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError("pack_image: JPEG encoding failed")
        body, fmt, encoding = buf.tobytes(), FORMAT_JPEG, "image/jpeg"
    return _IMAGE_HEADER.pack(IMAGE_MAGIC, w, h, fmt, ch, int(capture_time_us), int(seq) & 0xFFFFFFFF) + body, encoding


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame marker (ITU-T T.81 B.2.2), None if there is none."""
    if data[:2] != b"\xff\xd8":
        return None
    k = 2
    while k + 4 <= len(data):
        if data[k] != 0xFF:
            return None
        marker = data[k + 1]
        if marker == 0xFF:  # fill byte
            k += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            k += 2
            continue
        seg = (data[k + 2] << 8) | data[k + 3]
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if k + 9 > len(data):
                return None
            h, w = struct.unpack_from(">HH", data, k + 5)
            return w, h
        if marker == 0xDA:  # start of scan before any frame header
            return None
        k += 2 + seg
    return None


def unpack_image(payload: bytes, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[np.ndarray, int, int]:
    """``pack_image`` payload -> (gray image (H, W) uint8, capture_time_us, seq).

    ImageTooLarge (a ValueError) if the header or the JPEG frame header says more than max_pixels."""
    if len(payload) < _IMAGE_HEADER.size:
        raise ValueError(f"image payload of {len(payload)} bytes: shorter than its {_IMAGE_HEADER.size}-byte header")
    magic, w, h, fmt, ch, capture_us, seq = _IMAGE_HEADER.unpack_from(payload)
    if magic != IMAGE_MAGIC:
        raise ValueError(f"image payload: magic {magic!r}, expected {IMAGE_MAGIC!r}")
    if w * h > max_pixels:
        raise ImageTooLarge(f"image payload: {w}x{h} is above the limit of {max_pixels} pixels")
    body = payload[_IMAGE_HEADER.size:]
    if fmt == FORMAT_RAW:
        if len(body) != w * h * ch:
            raise ValueError(f"image payload: raw body of {len(body)} bytes, expected {w}x{h}x{ch}")
        image: np.ndarray = np.frombuffer(body, np.uint8).reshape((h, w, ch) if ch == 3 else (h, w))
    elif fmt == FORMAT_JPEG:
        import cv2

        size = jpeg_size(body)
        if size is None:
            raise ValueError("image payload: JPEG body without a frame header")
        if size[0] * size[1] > max_pixels:
            raise ImageTooLarge(f"image payload: JPEG of {size[0]}x{size[1]} is above the limit of {max_pixels} pixels")
        if size != (w, h):
            raise ValueError(f"image payload: JPEG of {size[0]}x{size[1]}, header says {w}x{h}")
        decoded = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_GRAYSCALE)
        if decoded is None or decoded.shape[:2] != (h, w):
            raise ValueError(f"image payload: JPEG body does not decode to {w}x{h}")
        image = np.asarray(decoded, dtype=np.uint8)
    else:
        raise ValueError(f"image payload: unknown format {fmt} (0 raw, 1 JPEG)")
    if image.ndim == 3:
        import cv2

        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image, capture_us, seq



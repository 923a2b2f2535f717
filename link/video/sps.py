"""The picture size an H.264 sequence parameter set claims (ITU-T H.264 section 7.3.2.1.1),
read before the decoder is given it, so that a crafted SPS is refused and named by its size."""
from __future__ import annotations

# profiles whose SPS carries chroma_format_idc, bit depths and scaling lists (7.3.2.1.1)
_HIGH_PROFILES = {100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135}


def nal_units(annexb: bytes) -> list[bytes]:
    """The NAL units of an Annex-B byte stream (start codes of 3 or 4 bytes)."""
    out, i = [], annexb.find(b"\x00\x00\x01")
    while i >= 0:
        j = annexb.find(b"\x00\x00\x01", i + 3)
        end = len(annexb) if j < 0 else j
        out.append(annexb[i + 3:end].rstrip(b"\x00") if j >= 0 else annexb[i + 3:end])
        i = j
    return [n for n in out if n]


def rbsp(nal: bytes) -> bytes:
    """A NAL unit's payload without its header byte and emulation prevention bytes (00 00 03)."""
    out, zeros = bytearray(), 0
    for b in nal[1:]:
        if zeros >= 2 and b == 3:
            zeros = 0
            continue
        out.append(b)
        zeros = zeros + 1 if b == 0 else 0
    return bytes(out)


class Bits:
    """An H.264 RBSP read bit by bit: ``u(n)``, ``ue()`` and ``se()`` (section 9.1); ValueError past the end."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def u(self, n: int) -> int:
        v = 0
        for _ in range(n):
            if self.pos >= 8 * len(self.data):
                raise ValueError("the RBSP ends early")
            v = (v << 1) | ((self.data[self.pos >> 3] >> (7 - (self.pos & 7))) & 1)
            self.pos += 1
        return v

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:
                raise ValueError("an Exp-Golomb code longer than 32 bits")
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k % 2 else -(k // 2)


def _skip_scaling_list(r: Bits, size: int) -> None:
    last = nxt = 8
    for _ in range(size):
        if nxt:
            nxt = (last + r.se() + 256) % 256
        last = nxt or last


def sps_size(sps_nal: bytes) -> tuple[int, int]:
    """(width, height) in pixels of the pictures an SPS NAL unit (header byte included)
    describes, after its frame cropping; ValueError for one that cannot be read."""
    r = Bits(rbsp(sps_nal))
    profile = r.u(8)
    r.u(16)              # constraint flags, level_idc
    r.ue()               # seq_parameter_set_id
    chroma = 1
    if profile in _HIGH_PROFILES:
        chroma = r.ue()
        if chroma == 3 and r.u(1):   # separate_colour_plane_flag: cropped as monochrome
            chroma = 0
        r.ue()
        r.ue()           # bit depths
        r.u(1)           # qpprime_y_zero_transform_bypass_flag
        if r.u(1):       # seq_scaling_matrix_present_flag
            for k in range(8 if chroma != 3 else 12):
                if r.u(1):
                    _skip_scaling_list(r, 16 if k < 6 else 64)
    r.ue()               # log2_max_frame_num_minus4
    poc_type = r.ue()
    if poc_type == 0:
        r.ue()
    elif poc_type == 1:
        r.u(1)
        r.se()
        r.se()
        for _ in range(min(r.ue(), 255)):
            r.se()
    r.ue()               # max_num_ref_frames
    r.u(1)               # gaps_in_frame_num_value_allowed_flag
    width_mbs = r.ue() + 1
    height_units = r.ue() + 1
    frame_mbs_only = r.u(1)
    width, height = 16 * width_mbs, 16 * height_units * (2 - frame_mbs_only)
    if not frame_mbs_only:
        r.u(1)           # mb_adaptive_frame_field_flag
    r.u(1)               # direct_8x8_inference_flag
    if r.u(1):           # frame_cropping_flag: the decoded picture is the cropped one (7.4.2.1.1)
        left, right, top, bottom = r.ue(), r.ue(), r.ue(), r.ue()
        unit_x = 2 if chroma in (1, 2) else 1
        unit_y = (2 if chroma == 1 else 1) * (2 - frame_mbs_only)
        width -= unit_x * (left + right)
        height -= unit_y * (top + bottom)
    if width <= 0 or height <= 0:
        raise ValueError(f"SPS: cropped to {width}x{height}")
    return width, height


def claimed_size(annexb: bytes) -> tuple[int, int] | None:
    """The largest picture size an access unit's SPSs claim; None without a readable SPS."""
    best: tuple[int, int] | None = None
    for nal in nal_units(annexb):
        if nal[0] & 0x1F != 7:
            continue
        try:
            w, h = sps_size(nal)
        except ValueError:
            continue
        if best is None or w * h > best[0] * best[1]:
            best = (w, h)
    return best

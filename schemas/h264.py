"""H.264 Annex B, as MCAP episodes carry it in ``foxglove.CompressedVideo``
(``schemas/external_v1.md`` section 7).

MP4 stores H.264 as AVCC (length-prefixed NAL units, SPS/PPS in the ``avcC`` extradata); MCAP and
Rerun want Annex B (start codes, SPS/PPS in each keyframe). These helpers are what the writers and
readers of episodes and raw sessions share.
"""

from __future__ import annotations

__all__ = ["NAL_SPS", "NAL_PPS", "NAL_IDR", "nal_unit_types", "annexb_parameter_sets"]

NAL_IDR, NAL_SPS, NAL_PPS = 5, 7, 8


def nal_unit_types(data: bytes) -> list[int]:
    """H.264 NAL unit types of an Annex B buffer, in order."""
    types: list[int] = []
    i = 0
    while True:
        j = data.find(b"\x00\x00\x01", i)
        if j < 0 or j + 3 >= len(data):
            return types
        types.append(data[j + 3] & 0x1F)
        i = j + 3


def annexb_parameter_sets(extradata: bytes | None) -> bytes:
    """SPS and PPS of an ``avcC`` record (MP4 extradata) as Annex B NAL units; b"" if none."""
    if not extradata:
        return b""
    if extradata[:1] != b"\x01":  # already Annex B
        return bytes(extradata)
    out, pos = bytearray(), 5
    for mask in (0x1F, 0xFF):  # number of SPS (5 bits), then of PPS (8 bits)
        if pos >= len(extradata):
            break
        count = extradata[pos] & mask
        pos += 1
        for _ in range(count):
            size = int.from_bytes(extradata[pos : pos + 2], "big")
            out += b"\x00\x00\x00\x01" + extradata[pos + 2 : pos + 2 + size]
            pos += 2 + size
    return bytes(out)

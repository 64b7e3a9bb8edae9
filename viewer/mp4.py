"""A raw session's camera MP4 as Rerun samples: H.264 packets as Annex B, or JPEG frames.

The same technique as ingest's passthrough (``umi_ingest/camera/video.py``, which a stage may not import):
demux with PyAV and convert each packet from MP4's AVCC to Annex B with FFmpeg's
``h264_mp4toannexb`` bitstream filter, which also puts SPS/PPS in front of every IDR. Nothing is
decoded. That is only right when decode order is display order (H.264 without B-frames); otherwise
the frames are decoded and each is logged as a JPEG (slower, but always shows what is there).

Frame ``i`` is the ``i``-th frame in display order, the ``i``-th row of the timestamps CSV.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2

from schemas.h264 import NAL_SPS, annexb_parameter_sets, nal_unit_types

__all__ = ["VideoSamples", "read_video_samples"]

_PROBE_PACKETS = 90


@dataclass
class VideoSamples:
    kind: str  # "h264" (Annex B access units) | "jpeg"
    data: list[bytes]  # one per frame, in frame order
    keyframes: list[int]
    width: int
    height: int
    truncated: str = ""  # why reading stopped early ("" when the whole file was read)


def _reorders(container, stream) -> bool:
    """True when frames come out of decode order (B-frames): pts do not rise with dts."""
    if stream.codec_context.has_b_frames:
        return True
    last = None
    try:
        for n, p in enumerate(container.demux(stream)):
            if n >= _PROBE_PACKETS:
                break
            if not p.size:
                continue
            if p.pts is None or (last is not None and p.pts <= last):
                return True
            last = p.pts
    finally:
        container.seek(0, stream=stream)
    return False


def _packets(path: Path, container, stream) -> Iterator[tuple[bytes, bool]]:
    bsf = av.BitStreamFilterContext("h264_mp4toannexb", stream)
    sets = annexb_parameter_sets(stream.codec_context.extradata)
    for p in container.demux(stream):
        if not p.size:
            continue
        key = bool(p.is_keyframe)
        for out in bsf.filter(p):
            data = bytes(out)
            if key and sets and NAL_SPS not in nal_unit_types(data):
                data = sets + data  # an IDR must carry SPS/PPS for a decoder to start there
            yield data, key


def read_video_samples(path: str | Path) -> VideoSamples:
    """Every frame of ``path``; a truncated or damaged file yields the frames before the damage
    and says why in ``truncated``."""
    path = Path(path)
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise ValueError(f"{path}: no video stream")
        stream = container.streams.video[0]
        cc = stream.codec_context
        width, height = cc.width, cc.height
        data: list[bytes] = []
        keys: list[int] = []
        truncated = ""
        passthrough = cc.name == "h264" and not _reorders(container, stream)
        try:
            if passthrough:
                for sample, key in _packets(path, container, stream):
                    if key:
                        keys.append(len(data))
                    data.append(sample)
            else:
                stream.thread_type = "AUTO"
                for frame in container.decode(stream):
                    ok, jpg = cv2.imencode(".jpg", frame.to_ndarray(format="bgr24"))
                    if ok:
                        data.append(jpg.tobytes())
        except (av.FFmpegError, OSError) as exc:
            truncated = f"stopped after {len(data)} frames: {exc}"
    return VideoSamples("h264" if passthrough else "jpeg", data, keys, width, height, truncated)

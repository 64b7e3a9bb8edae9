"""MP4 files of many episodes, frame ``i`` of the file at ``i / fps``: passed through or encoded.

LeRobot finds a frame by time: its torchcodec path takes index ``round(t * average_fps)`` in the
file, its PyAV path the frame whose pts is nearest ``t`` (within 1e-4 s). So every sample of a
file sits on the grid ``pts = slot / fps`` (one slot per sample, no gaps), and an episode's
``from_timestamp`` is the slot of its first frame over ``fps``.

- *Passthrough* (:meth:`Mp4Writer.write_packet`): the episode's own H.264 access units are muxed
  as they are (Annex B in, AVCC in the MP4, by FFmpeg's mov muxer), nothing decoded or encoded.
  The lead-in messages before the episode's first frame (from the keyframe the stream starts at)
  are muxed too, on the slots just before the episode: they are in the file but outside every
  episode's from/to range. One passthrough file holds one H.264 configuration (SPS and PPS):
  episodes with other parameter sets start a new file.
- *Encoding* (:meth:`Mp4Writer.encode`): libx264 (yuv420p, no B-frames, CRF 18, GOP 30, preset
  veryfast) or libsvtav1 (LeRobot's default AV1 settings: yuv420p, GOP 2, CRF 30; preset 12),
  each episode starting with a keyframe.
"""

from __future__ import annotations

import io
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from schemas.h264 import NAL_PPS, NAL_SPS

__all__ = ["ENCODERS", "Mp4Writer", "parameter_sets", "video_info"]

# --video-codec -> (FFmpeg encoder, options)
ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    "h264": ("libx264", {"crf": "18", "preset": "veryfast", "g": "30", "bf": "0"}),
    "av1": ("libsvtav1", {"crf": "30", "g": "2", "preset": "12"}),
}


def parameter_sets(annexb: bytes) -> bytes:
    """The SPS and PPS NAL units of an Annex B access unit, concatenated (b"" when none)."""
    out = bytearray()
    starts = []
    i = 0
    while (j := annexb.find(b"\x00\x00\x01", i)) >= 0:
        starts.append(j + 3)
        i = j + 3
    for n, s in enumerate(starts):
        end = starts[n + 1] - 3 if n + 1 < len(starts) else len(annexb)
        nal = annexb[s:end].rstrip(b"\x00")
        if nal and nal[0] & 0x1F in (NAL_SPS, NAL_PPS):
            out += b"\x00\x00\x00\x01" + nal
    return bytes(out)


class Mp4Writer:
    """One MP4 file: ``mode`` ``"passthrough"`` (H.264 packets, ``first_keyframe`` gives the
    stream's parameters) or ``"encode"`` (``codec`` of :data:`ENCODERS`, frames of
    ``width`` x ``height``). ``slots``: samples written (the next sample's grid slot)."""

    def __init__(
        self,
        path: Path,
        fps: int,
        mode: str,
        *,
        first_keyframe: bytes | None = None,
        codec: str = "h264",
        width: int = 0,
        height: int = 0,
        threads: int = 0,
    ) -> None:
        self.path, self.fps, self.mode, self.codec = path, fps, mode, codec
        self.slots = 0
        self.bytes = 0
        self.frames_encoded = 0
        self.signature = b""
        path.parent.mkdir(parents=True, exist_ok=True)
        self._out = av.open(str(path), "w", format="mp4")
        self._tb = Fraction(1, fps)
        if mode == "passthrough":
            assert first_keyframe is not None
            # A raw H.264 demuxer reads the parameter sets; its stream is the template.
            self._tmpl = av.open(io.BytesIO(first_keyframe), format="h264")
            template = self._out.add_stream_from_template(self._tmpl.streams.video[0])
            assert isinstance(template, av.VideoStream)
            self._stream = template
            self._stream.time_base = self._tb
            self.signature = parameter_sets(first_keyframe)
        else:
            name, options = ENCODERS[codec]
            stream = self._out.add_stream(name, rate=fps, options=dict(options))
            assert isinstance(stream, av.VideoStream)
            stream.width, stream.height = width, height
            stream.pix_fmt = "yuv420p"
            stream.time_base = self._tb
            stream.codec_context.time_base = self._tb
            stream.codec_context.thread_count = threads
            self._stream = stream

    def _mux(self, packets: list[av.Packet]) -> None:
        for p in packets:
            self.bytes += p.size
            self._out.mux(p)

    def write_packet(self, data: bytes, keyframe: bool) -> None:
        """Passthrough: one Annex B access unit on the next slot."""
        p = av.Packet(data)
        p.stream = self._stream
        p.time_base = self._tb
        p.pts = p.dts = self.slots
        p.duration = 1
        p.is_keyframe = keyframe
        self.slots += 1
        self._mux([p])

    def encode(self, frame: av.VideoFrame | np.ndarray, keyframe: bool = False) -> None:
        """Encoding: one image (an RGB (H, W, 3) uint8 array or a decoded frame) on the next slot."""
        if isinstance(frame, np.ndarray):
            frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
        if frame.format.name != "yuv420p":
            frame = frame.reformat(format="yuv420p")
        frame.pts = self.slots
        frame.time_base = self._tb
        frame.pict_type = (
            av.video.frame.PictureType.I if keyframe else av.video.frame.PictureType.NONE
        )
        self.slots += 1
        self.frames_encoded += 1
        self._mux(self._stream.encode(frame))

    def close(self) -> None:
        if self.mode == "encode":
            self._mux(self._stream.encode(None))
        self._out.close()
        if self.mode == "passthrough":
            self._tmpl.close()


def video_info(path: Path) -> dict[str, object]:
    """The ``info`` block of a video feature, read from an MP4 as LeRobot's ``get_video_info``."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {
            "video.height": s.codec_context.height,
            "video.width": s.codec_context.width,
            "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.codec_context.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(s.base_rate) if s.base_rate else 0,
            "video.channels": 3,
            "has_audio": len(c.streams.audio) > 0,
        }

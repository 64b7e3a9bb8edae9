"""Wrist-camera video for episodes: H.264 passed through as Annex B, decoded from the same packets.

Conventions, stated once:

- Frame ``i`` is the ``i``-th frame of the video in display order, counting from 0: row ``i`` of
  the camera's timestamps CSV (``raw_session_v1.md``).
- Output packets are what a ``foxglove.CompressedVideo`` message holds: one access unit per frame,
  H.264 Annex B, keyframes (IDR) carrying SPS and PPS, no B-frames, so decode order is display
  order (``mcap_episode_v1.md``).
- *Passthrough*: when the source is H.264 without frame reordering (no B-frames: the decoder
  reports ``has_b_frames == 0`` and pts rise with dts), packets are copied, converted from MP4's
  AVCC to Annex B by FFmpeg's ``h264_mp4toannexb`` bitstream filter (which also puts SPS/PPS in
  front of every IDR). Otherwise (another codec, B-frames) frames are decoded and re-encoded
  with libx264 (no B-frames, an IDR every ``gop`` frames, SPS/PPS on each IDR).
- :meth:`H264Passthrough.frames` with ``decode`` set pairs each output packet with its image,
  decoded from that very packet by a fresh H.264 decoder: one read of the file gives what the
  MCAP stores and what the width detector sees, and they cannot differ.
  :meth:`H264Passthrough.decoded` is the images-only path (the source decoder, threaded).

Episodes start anywhere, but a video stream can only start at a keyframe. With passthrough,
:meth:`H264Passthrough.frames` therefore starts at the keyframe at or before ``start`` and marks the
frames before ``start`` as ``lead_in``: write them with their own (true, earlier) timestamps, so that
Foxglove and Rerun decode from that keyframe and show frame ``start`` exactly when the episode
begins. Dropping them instead would leave the first frames of the episode undecodable (they refer to
the dropped ones) until the next keyframe, up to one GOP (1 s in the simulator's files). Lead-in
frames are not episode frames: frame ``k`` of an episode is the ``k``-th camera message at or after
the episode's ``t_start_ns``. When re-encoding, the stream simply starts with an IDR at ``start``
and there is no lead-in.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from os import PathLike
from pathlib import Path

import av
import cv2
import numpy as np

from schemas.h264 import annexb_parameter_sets, nal_unit_types

__all__ = [
    "VideoFrame",
    "VideoInfo",
    "H264Passthrough",
    "encode_jpeg",
    "nal_unit_types",
    "annexb_parameter_sets",
]

_PROBE_PACKETS = 90  # pts order over the first GOPs tells whether frames are reordered
_NAL_IDR, _NAL_SPS, _NAL_PPS = 5, 7, 8


@dataclass(frozen=True)
class VideoFrame:
    """One output frame: ``data`` is an Annex B access unit; ``image`` is set when decoding."""

    index: int
    data: bytes
    keyframe: bool
    lead_in: bool = False
    image: np.ndarray | None = None


@dataclass(frozen=True)
class VideoInfo:
    """What :class:`H264Passthrough` found in a video, and whether it passes packets through."""

    path: str
    codec: str
    width: int
    height: int
    fps: float
    n_frames: int
    keyframes: tuple[int, ...]  # source keyframe indices (the passthrough stream's entry points)
    passthrough: bool
    reason: str  # why not passthrough ("" when passthrough)


class H264Passthrough:
    """Read a camera video once: Annex B packets for CompressedVideo, optionally decoded images.

    ``decode``: ``None`` (packets only: no decoding, fast), ``"gray"`` (the luma plane as an
    ``(H, W)`` uint8 array: what the finger-tag detector wants) or ``"rgb"`` (``(H, W, 3)``).
    ``reencode``: ``None`` chooses (passthrough when the source allows), ``True`` forces
    re-encoding. ``gop``, ``crf`` and ``preset`` apply to re-encoding only.
    """

    def __init__(
        self,
        path: str | PathLike,
        decode: str | None = None,
        *,
        reencode: bool | None = None,
        gop: int | None = None,
        crf: int = 18,
        preset: str = "veryfast",
    ):
        if decode not in (None, "gray", "rgb"):
            raise ValueError(f"decode must be None, 'gray' or 'rgb', got {decode!r}")
        self.path = Path(path)
        self.decode = decode
        self._container = av.open(str(self.path))
        try:
            self._stream = self._container.streams.video[0]
        except IndexError:
            self._container.close()
            raise ValueError(f"{self.path}: no video stream") from None
        # Before any decoding: a codec's threading cannot change once it is open.
        self._stream.codec_context.thread_type = "AUTO"
        self._dts = self._frame_dts()
        passthrough, reason = self._can_pass_through()
        if reencode:
            passthrough, reason = False, "re-encoding was asked for"
        rate = self._stream.average_rate or self._stream.guessed_rate or Fraction(30)
        self._rate = Fraction(rate)
        self.crf, self.preset = crf, preset
        self.gop = gop or max(1, round(float(self._rate)))
        cc = self._stream.codec_context
        self.info = VideoInfo(
            path=str(self.path),
            codec=cc.name,
            width=cc.width,
            height=cc.height,
            fps=float(self._rate),
            n_frames=len(self._dts),
            keyframes=self._keyframes,
            passthrough=passthrough,
            reason=reason,
        )

    # --- probing ----------------------------------------------------------------------------

    def _frame_dts(self) -> list[int]:
        """Decode timestamps of every packet, in order, and the keyframe indices.

        From the container's index when it has one entry per frame (MP4 does: no data is read),
        else from one pass over the packets.
        """
        s = self._stream
        entries = s.index_entries
        if len(entries) and (s.frames in (0, len(entries))):
            self._keyframes = tuple(i for i, e in enumerate(entries) if e.is_keyframe)
            return [e.timestamp for e in entries]
        dts: list[int] = []
        keys: list[int] = []
        for p in self._container.demux(s):
            if p.size:
                if p.dts is None:
                    raise RuntimeError(f"{self.path}: packet {len(dts)} has no decode timestamp")
                if p.is_keyframe:
                    keys.append(len(dts))
                dts.append(p.dts)
        self._container.seek(0, stream=s)
        self._keyframes = tuple(keys)
        return dts

    def _can_pass_through(self) -> tuple[bool, str]:
        cc = self._stream.codec_context
        if cc.name != "h264":
            return False, f"codec is {cc.name}, not h264"
        if cc.has_b_frames:
            return False, "the decoder reports B-frames (has_b_frames), so frames are reordered"
        last = None
        for n, p in enumerate(self._container.demux(self._stream)):
            if n >= _PROBE_PACKETS or not p.size:
                break
            if p.pts is None or (last is not None and p.pts <= last):
                self._container.seek(0, stream=self._stream)
                return False, "pts do not rise in decode order (B-frames)"
            last = p.pts
        self._container.seek(0, stream=self._stream)
        if not self._keyframes or self._keyframes[0] != 0:
            return False, "the video does not start with a keyframe"
        return True, ""

    # --- iteration --------------------------------------------------------------------------

    def keyframe_at_or_before(self, index: int) -> int:
        """The source keyframe a passthrough stream covering frame ``index`` must start at."""
        k = bisect.bisect_right(self._keyframes, index) - 1
        return self._keyframes[max(k, 0)]

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[VideoFrame]:
        """Frames ``start .. stop - 1`` (to the end when ``stop`` is None), plus the lead-in frames
        before ``start`` back to a keyframe when passing through (see the module docstring)."""
        n = len(self._dts)
        stop = n if stop is None else min(stop, n)
        if not 0 <= start < stop:
            return iter(())
        if self.info.passthrough:
            return self._passthrough(start, stop)
        return self._reencode(start, stop)

    def __iter__(self) -> Iterator[VideoFrame]:
        return self.frames()

    def decoded(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """``(frame index, image)`` for frames ``start .. stop - 1``: no packets kept, no lead-in.

        Decodes the source stream directly (threaded), for when only images are needed.
        """
        mode = self.decode or "gray"
        n = len(self._dts)
        stop = n if stop is None else min(stop, n)
        if not 0 <= start < stop:
            return
        s = self._stream
        if self.info.passthrough:
            self._seek(self.keyframe_at_or_before(start))
            index = None
        else:
            self._seek(0)  # reordered frames: count from the start, their dts are not theirs
            index = 0
        for frame in self._container.decode(s):
            if index is None:
                if frame.dts is None:
                    raise RuntimeError(f"{self.path}: a frame has no decode timestamp")
                index = bisect.bisect_left(self._dts, frame.dts)
            if index >= stop:
                break
            if index >= start:
                yield index, _image(frame, mode)
            index += 1

    def _seek(self, index: int) -> None:
        self._container.seek(self._dts[index], stream=self._stream, backward=True)

    def _packets(self, first: int) -> Iterator[tuple[int, av.Packet]]:
        """Source packets from frame ``first`` (a keyframe) on, with their frame index."""
        s = self._stream
        self._seek(first)
        index = last_pts = None
        for p in self._container.demux(s):
            if not p.size:
                continue
            if last_pts is not None and p.pts is not None and p.pts <= last_pts:
                raise RuntimeError(
                    f"{self.path}: frames are reordered (B-frames) past the probed start; "
                    "open it with reencode=True"
                )
            last_pts = p.pts
            if index is None:
                # The seek lands on a keyframe at or before the target: find where we are.
                if p.dts is None:
                    raise RuntimeError(f"{self.path}: a packet has no decode timestamp")
                index = bisect.bisect_left(self._dts, p.dts)
                if index >= len(self._dts) or self._dts[index] != p.dts:
                    raise RuntimeError(f"{self.path}: packet dts {p.dts} not in the index")
            if index >= first:
                yield index, p
            index += 1

    def _passthrough(self, start: int, stop: int) -> Iterator[VideoFrame]:
        first = self.keyframe_at_or_before(start)
        bsf = av.BitStreamFilterContext("h264_mp4toannexb", self._stream)
        parameter_sets = annexb_parameter_sets(self._stream.codec_context.extradata)
        decoder = _Decoder(self.decode)
        for index, packet in self._packets(first):
            if index >= stop:
                break
            key = packet.is_keyframe
            out = bsf.filter(packet)  # takes the packet's data
            if len(out) != 1:
                raise RuntimeError(
                    f"{self.path}: frame {index}: the bitstream filter gave {len(out)} packets"
                )
            data = bytes(out[0])
            types = nal_unit_types(data)
            if key and _NAL_IDR not in types:
                key = False  # a recovery-point I-frame: decoders cannot start there
            if key and not {_NAL_SPS, _NAL_PPS} <= set(types):
                data = parameter_sets + data
            yield from decoder.push(VideoFrame(index, data, key, lead_in=index < start))
        yield from decoder.flush()

    def _reencode(self, start: int, stop: int) -> Iterator[VideoFrame]:
        s = self._stream
        self._seek(0)
        encoder = _Encoder(
            self.info.width, self.info.height, self._rate, self.gop, self.crf, self.preset
        )
        decoder = _Decoder(self.decode)
        index = 0
        for frame in self._container.decode(s):
            if index >= stop:
                break
            if index >= start:
                for vf in encoder.encode(frame, index):
                    yield from decoder.push(vf)
            index += 1
        for vf in encoder.flush():
            yield from decoder.push(vf)
        yield from decoder.flush()

    # --- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> H264Passthrough:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB ``(H, W, 3)`` or gray ``(H, W)`` uint8 image, for CompressedImage."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # cv2 writes BGR
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


# Pixel formats whose first plane is the 8-bit luma: the grayscale image as it is.
_LUMA_FIRST = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "nv12", "gray"})


def _image(frame: av.VideoFrame, mode: str) -> np.ndarray:
    if mode == "rgb":
        return frame.to_ndarray(format="rgb24")
    if frame.format.name in _LUMA_FIRST:
        plane = frame.planes[0]
        # A plane is a buffer; PyAV's stubs do not say so.
        luma = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)  # type: ignore[call-overload]
        # A read-only view into the decoded frame (which it keeps alive), not a copy: OpenCV
        # takes the row stride as it is, and the copy cost 5 % of a 1440x1080 ingest.
        view = luma[:, : plane.width]
        view.flags.writeable = False
        return view
    return frame.to_ndarray(format="gray")


class _Decoder:
    """Decodes output packets in order, pairing each with its image (or passes them through)."""

    def __init__(self, mode: str | None):
        self.mode = mode
        self._pending: deque[VideoFrame] = deque()
        if mode is not None:
            self._codec = av.CodecContext.create("h264", "r")
            self._codec.thread_type = "AUTO"

    def push(self, vf: VideoFrame) -> Iterator[VideoFrame]:
        if self.mode is None:
            yield vf
            return
        self._pending.append(vf)
        # Frame threading delays output by a few packets; without B-frames order is kept.
        for frame in self._codec.decode(av.Packet(vf.data)):
            yield self._pair(frame)

    def flush(self) -> Iterator[VideoFrame]:
        if self.mode is None:
            return
        for frame in self._codec.decode(None):
            yield self._pair(frame)
        if self._pending:
            raise RuntimeError(f"{len(self._pending)} frame(s) did not decode")

    def _pair(self, frame: av.VideoFrame) -> VideoFrame:
        vf = self._pending.popleft()
        assert self.mode is not None  # only decoding decoders pair frames
        return VideoFrame(vf.index, vf.data, vf.keyframe, vf.lead_in, _image(frame, self.mode))


class _Encoder:
    """libx264 without B-frames; packets come back in order, Annex B with SPS/PPS on each IDR."""

    def __init__(self, width: int, height: int, rate: Fraction, gop: int, crf: int, preset: str):
        self._codec = av.CodecContext.create("libx264", "w")
        self._codec.width, self._codec.height = width, height
        self._codec.pix_fmt = "yuv420p"
        self._codec.time_base = 1 / rate
        self._codec.framerate = rate
        # No global header: libx264 then repeats SPS/PPS in-band before every IDR.
        self._codec.options = {
            "bf": "0",
            "g": str(gop),
            "keyint_min": str(gop),
            "sc_threshold": "0",
            "crf": str(crf),
            "preset": preset,
        }
        self._index_of_pts: dict[int, int] = {}
        self._n = 0

    def encode(self, frame: av.VideoFrame, index: int) -> Iterator[VideoFrame]:
        frame = frame.reformat(format="yuv420p") if frame.format.name != "yuv420p" else frame
        frame.pts = self._n
        frame.time_base = self._codec.time_base
        frame.pict_type = av.video.frame.PictureType.NONE
        self._index_of_pts[self._n] = index
        self._n += 1
        yield from self._out(self._codec.encode(frame))

    def flush(self) -> Iterator[VideoFrame]:
        yield from self._out(self._codec.encode(None))

    def _out(self, packets) -> Iterator[VideoFrame]:
        for p in packets:
            data = bytes(p)
            key = _NAL_IDR in nal_unit_types(data)
            yield VideoFrame(self._index_of_pts.pop(p.pts), data, key)

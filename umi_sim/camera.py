"""Wrist-camera timing and H.264 video, as the Hikrobot SDK and a recording PC produce them.

Clocks (all int64 ns): the true exposure instant (mid-exposure) is on the host clock, which is also
the trackers' clock. The camera stamps each frame with its own ``device_time_ns``: another epoch, and a
slow drift of tens of ppm. The host stamps ``host_time_ns`` when the frame arrives: later than the
exposure by a per-rig latency (the camera-to-tracker clock offset the pipeline must estimate) plus
transfer jitter. Frames lost on the way show as gaps in the frame counter, and are in neither the
video nor the timestamps file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np


@dataclass(frozen=True)
class CameraClock:
    latency_ns: int  # host_time_ns - true exposure host time, mean
    device_epoch_ns: int
    drift_ppm: float
    jitter_ns: float  # mean of the exponential transfer jitter added to host_time_ns
    drop_probability: float


@dataclass
class FrameTimes:
    frame_counter: np.ndarray  # of the frames that reached the host
    exposure_s: np.ndarray  # true mid-exposure, seconds since the session's host epoch
    device_time_ns: np.ndarray
    host_time_ns: np.ndarray
    dropped_counters: np.ndarray


def frame_times(
    duration_s: float,
    fps: float,
    clock: CameraClock,
    host_epoch_ns: int,
    first_counter: int,
    rng: np.random.Generator,
) -> FrameTimes:
    n = int(duration_s * fps)
    exposure = np.arange(n) / fps + rng.uniform(0.0, 1.0 / fps) + rng.normal(0, 20e-6, n)
    counter = first_counter + np.arange(n, dtype=np.int64)
    # Drops come alone or in short bursts (a USB hiccup).
    drop = rng.random(n) < clock.drop_probability
    for i in np.flatnonzero(drop):
        drop[i : i + int(rng.integers(1, 4))] = True
    drop[:2] = drop[-2:] = False
    keep = ~drop
    device = clock.device_epoch_ns + np.round(exposure * 1e9 * (1.0 + clock.drift_ppm * 1e-6))
    host = host_epoch_ns + np.round(
        exposure * 1e9 + clock.latency_ns + rng.exponential(clock.jitter_ns, n)
    )
    return FrameTimes(
        frame_counter=counter[keep],
        exposure_s=exposure[keep],
        device_time_ns=device[keep].astype(np.int64),
        host_time_ns=host[keep].astype(np.int64),
        dropped_counters=counter[drop],
    )


class H264Writer:
    """Writes RGB frames to an MP4 the way a recorder would: constant 30 fps, no B-frames.

    Single-threaded x264 with ``bitexact`` flags so that the same frames give the same bytes.
    """

    def __init__(self, path: Path, width: int, height: int, fps: int = 30, crf: int = 18):
        self._container = av.open(
            str(path), mode="w", format="mp4", options={"fflags": "+bitexact"}
        )
        self._stream = self._container.add_stream(
            "libx264",
            rate=fps,
            options={
                "preset": "veryfast",
                "crf": str(crf),
                "bf": "0",
                "g": str(fps),
                "flags": "+bitexact",
            },
        )
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.codec_context.thread_count = 1
        self._n = 0

    def write(self, rgb: np.ndarray) -> None:
        # Convert with OpenCV rather than letting swscale do it inside PyAV: its SIMD paths left
        # the last partial block of a frame not exactly reproducible, and the same seed must give
        # the same bytes.
        yuv = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)
        frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        frame.pts = self._n
        self._n += 1
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()

    def __enter__(self) -> H264Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""How many frames a camera's MP4 really holds, found cheaply (packets counted, nothing decoded).

What ``umi validate`` checks a session's videos with, so that a file ingest would refuse (empty,
cut, not a video) is reported before ingest: PyAV opens the container (an MP4 cut before its
``moov`` index does not open), then every packet of the video stream is read. A file whose index
lists more frames than its packets hold was cut after the index (a "faststart" MP4).
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import av

__all__ = ["VideoProbe", "probe_video"]


@dataclass(frozen=True)
class VideoProbe:
    n_frames: int  # packets of the video stream that could be read (0 when it did not open)
    problem: str = ""  # what is wrong with the file ("" when nothing)


def probe_video(path: str | PathLike[str]) -> VideoProbe:
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        return VideoProbe(0, f"cannot read the video: {exc.strerror or exc}")
    if size == 0:
        return VideoProbe(0, "empty video file (0 bytes)")
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as exc:
        return VideoProbe(0, f"not a readable video (cut before its index, or not an MP4): {exc}")
    with container:
        if not container.streams.video:
            return VideoProbe(0, "no video stream in the file")
        stream = container.streams.video[0]
        indexed = int(stream.frames or 0)
        n = 0
        try:
            for packet in container.demux(stream):
                n += packet.size > 0
        except (av.FFmpegError, OSError, ValueError) as exc:
            return VideoProbe(n, f"the video breaks off after {n} frames: {exc}")
    if indexed > n:
        return VideoProbe(n, f"cut: its index lists {indexed} frames, the file holds {n}")
    return VideoProbe(n)

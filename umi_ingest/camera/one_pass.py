"""One decode of one camera's video gives everything ingest measures on images.

A chain of small stages over the decoded frames, webdataset-style: decode (gray, full resolution)
-> measure the finger tags (full resolution, ROI) -> downscale -> image statistics -> the clock
estimator's image motion. The clock estimator pulls frames; whatever it does not pull (an override
needs no estimate, a video longer than its timestamps) is drained so every frame is measured.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from umi_ingest.camera.image_stats import ImageStats
from umi_ingest.camera.pyramid import halve, halvings_to
from umi_ingest.camera.video import H264Passthrough
from umi_ingest.clock import ClockAlignment, align_camera
from umi_ingest.inputs import IngestError, SessionInputs
from umi_ingest.width.measure import TagWidthMeter

# Image statistics and motion need no more: the frame is halved while it stays at least this wide.
WORK_WIDTH_PX = 320


@dataclass
class CameraAnalysis:
    side: str
    n_video: int  # frames decoded from the video
    tag_distance_m: np.ndarray  # (n_video,), NaN where not measured
    stats: dict[str, np.ndarray]  # (n_video,) each, see image_stats
    clock: ClockAlignment
    decode_error: str = ""  # why decoding stopped early (a truncated file), else ""
    notes: list[str] = field(default_factory=list)


def _decode(video: H264Passthrough, errors: list[str]) -> Iterator[np.ndarray]:
    try:
        for _, gray in video.decoded():
            yield gray
    except Exception as exc:  # noqa: BLE001 - a cut or corrupt file ends the stream, it is reported
        errors.append(f"decoding stopped: {type(exc).__name__}: {exc}")


def analyse_camera(
    inputs: SessionInputs,
    side: str,
    override_offset_ms: float | None,
    progress=None,
) -> CameraAnalysis:
    cam = inputs.cameras[side]
    path = inputs.root / cam["video_file"]
    try:
        video = H264Passthrough(path, decode="gray")
    except Exception as exc:  # noqa: BLE001 - unreadable container: the session cannot be used
        raise IngestError(f"{path}: cannot open the video ({type(exc).__name__}: {exc})") from exc
    grip = inputs.grippers.get(side, {})
    meter = None
    if grip.get("width_source") == "finger_tags":
        meter = TagWidthMeter(
            cam["intrinsics"],
            grip["tag_ids"],
            grip["tag_size_m"],
            grip.get("width_calibration"),
        )
    distances: list[float] = []
    stats = ImageStats()
    errors: list[str] = []
    total = video.info.n_frames

    def measured() -> Iterator[np.ndarray]:
        for gray in _decode(video, errors):
            distances.append(meter.measure(gray)[0] if meter else float("nan"))
            small = halve(gray, halvings_to(gray.shape[1], WORK_WIDTH_PX))
            stats.add(small)
            if progress and len(distances) % 30 == 0:
                progress(f"{side} camera", len(distances), total)
            yield small

    frames = measured()
    with video:
        clock = align_camera(
            inputs.root,
            inputs.doc,
            cam,
            inputs.timestamps[side],
            inputs.logs.get(f"{side}_gripper"),
            override_offset_ms=override_offset_ms,
            frames=frames,
        )
        for _ in frames:  # drain what the estimator did not need
            pass
    if progress:
        progress(f"{side} camera", len(distances), max(total, len(distances)))
    return CameraAnalysis(
        side=side,
        n_video=len(distances),
        tag_distance_m=np.asarray(distances, dtype=np.float64),
        stats=stats.arrays(),
        clock=clock,
        decode_error="; ".join(errors),
    )

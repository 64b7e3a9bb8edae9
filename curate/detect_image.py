"""Detectors on the camera images: motion blur, over- and under-exposure, frozen frames.

Measured by :mod:`curate.image_pass` on every camera of the episode. Thresholds:
- blur: contrast-normalised sharpness (variance of the Laplacian over the squared mean grey level,
  :func:`relative_sharpness`) under a quarter of the episode's 90th percentile for at least 5
  frames (1/6 s): the scene is the same, so a sharp frame and a smeared one of it differ by far
  more than that, and the reference survives blur over up to 9/10 of the episode (a short episode
  can be mostly blurred). Normalised because the Laplacian's variance scales with the square of
  the exposure: a frame at half the light has a quarter of it and is no blurrier. Frames the
  exposure detector flags are left out (neither blurred nor part of the reference): clipped
  highlights and crushed shadows lose their texture too, and that fault is the exposure's.
- over-exposure: a quarter or more of the pixels saturated (>= 250), or a mean grey level over 160
  with the highlights clipped (the brightest 1 % saturated): auto-exposure aims the mean near
  mid-grey (~118), so a mean that high is over half a stop too much light, and the clipping says
  texture is lost. The mean measures the exposure; how much of the image then clips depends on
  how much of the scene is bright, so it only confirms (asking a tenth of the image to clip, as
  before, let a scene with few bright surfaces stay unflagged at twice the light). A window or a
  lamp in view saturates part of the image without lifting the mean that far; the real webcam
  photos of fixtures/aruco_photos (mean 140-173, under 0.3 % saturated as taken) are not flagged,
  and are from a quarter to three eighths of a stop brighter.
  Under-exposure: the brightest 1 % of pixels below 64, a quarter of the range (two bits of signal
  lost), or a mean under 25. Both for at least 5 frames.
- frozen: a frame whose image barely changed (``schemas.qc.frozen``: mean absolute difference
  under ``FROZEN_CHANGE_GREY`` on the 160 px copy, far under a live sensor's noise) while its
  gripper moved (``schemas.qc.moved``), so the image must have changed; runs of 2 frames or more
  (one repeated frame is a driver hiccup that ingest counts; two in a row is a stalled camera).
"""

from __future__ import annotations

import numpy as np

from curate.episode_view import EpisodeView
from curate.flags import ERROR, WARNING, Flag, episode_detector, feature, merge_close, runs
from curate.image_pass import ImageStats
from schemas import qc as Q

BLUR_RATIO = 0.25
SHARP_REF_PCT = 90
MIN_FRAMES = 5
SATURATED_SHARE = 0.25
BRIGHT_SATURATED_SHARE = 0.01
BRIGHT_MEAN = 160.0
DARK_P99 = 64.0
DARK_MEAN = 25.0
FROZEN_MIN_FRAMES = 2


def _sides(view: EpisodeView) -> list[str]:
    return [s for s in view.episode.cameras]


def relative_sharpness(im: ImageStats) -> np.ndarray:
    """Per frame, the Laplacian's variance over the squared mean grey level: unchanged by a
    change of exposure (both scale with the gain squared), lowered by blur (which keeps the mean)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(im.brightness > 0, im.sharpness / im.brightness**2, np.nan)


def exposure_masks(im: ImageStats) -> tuple[np.ndarray, np.ndarray]:
    """bool per frame: (over-exposed, under-exposed), before the 5-frame minimum."""
    sat, mean = np.nan_to_num(im.saturated), np.nan_to_num(im.brightness)
    over = (sat >= SATURATED_SHARE) | ((sat >= BRIGHT_SATURATED_SHARE) & (mean > BRIGHT_MEAN))
    under = (np.nan_to_num(im.p99, nan=255) < DARK_P99) | (
        np.nan_to_num(im.brightness, nan=255) < DARK_MEAN
    )
    return over, under


def blur_ratio(im: ImageStats) -> np.ndarray:
    """Per frame, :func:`relative_sharpness` over the episode's 90th percentile of it; NaN on the
    frames flagged for exposure (and everywhere when no frame has a usable reference)."""
    over, under = exposure_masks(im)
    s_ = np.where(over | under, np.nan, relative_sharpness(im))
    ref = np.nanpercentile(s_, SHARP_REF_PCT) if np.isfinite(s_).any() else np.nan
    if not np.isfinite(ref) or ref <= 0:
        return np.full(len(s_), np.nan)
    return np.asarray(s_ / ref)


def blurred_spans(ratio: np.ndarray) -> list[tuple[int, int]]:
    """Half-open runs of :func:`blur_ratio` under ``BLUR_RATIO`` for ``MIN_FRAMES`` or more."""
    return merge_close(runs(np.nan_to_num(ratio, nan=1) < BLUR_RATIO, MIN_FRAMES), 5)


@episode_detector(Q.MOTION_BLUR, images=True)
def motion_blur(view: EpisodeView) -> list[Flag]:
    flags = []
    for side in _sides(view):
        ratio = blur_ratio(view.images(side))
        for s, e in blurred_spans(ratio):
            r = float(np.nanmin(ratio[s:e]))
            flags.append(
                Flag(
                    "motion_blur",
                    f"{side} camera blurred: sharpness down to {r:.0%} of the episode's usual",
                    s,
                    e,
                    ERROR,
                    r,
                )
            )
    return flags


@episode_detector(Q.EXPOSURE, images=True)
def exposure(view: EpisodeView) -> list[Flag]:
    flags = []
    for side in _sides(view):
        im = view.images(side)
        over, under = exposure_masks(im)
        for mask, what, values in ((over, "over", im.saturated), (under, "under", im.p99)):
            for s, e in merge_close(runs(mask, MIN_FRAMES), 5):
                v = float(np.nanmax(values[s:e]) if what == "over" else np.nanmin(values[s:e]))
                detail = f"{v:.0%} of pixels saturated" if what == "over" else f"99th pct {v:.0f}"
                flags.append(
                    Flag("exposure", f"{side} camera {what}-exposed ({detail})", s, e, ERROR, v)
                )
    return flags


@episode_detector(Q.FROZEN_FRAMES, images=True)
def frozen_frames(view: EpisodeView) -> list[Flag]:
    flags = []
    for side in _sides(view):
        im = view.images(side)
        arm = view.episode.arms.get(side)
        if arm is None:
            continue
        frozen = Q.frozen(im.change) & Q.moved(arm.T_world_tcp)
        for s, e in merge_close(runs(frozen, 1), 3):
            if frozen[s:e].sum() < FROZEN_MIN_FRAMES:
                continue
            dur = (e - s) / view.fps
            flags.append(
                Flag(
                    "frozen_frames",
                    f"{side} camera repeats its image for {e - s} frames while moving",
                    s - 1 if s > 0 else s,  # the first repeat shows frame s-1 again
                    e,
                    ERROR if dur >= 0.2 else WARNING,
                    dur,
                )
            )
    return flags


@feature("image", images=True)
def image_features(view: EpisodeView) -> dict:
    """A perceptual fingerprint per camera: the dHash of 8 frames spread over the episode."""
    out = {}
    for side in _sides(view):
        dh = view.images(side).dhash
        picks = np.linspace(0, len(dh) - 1, 8).round().astype(int) if len(dh) else np.zeros(0, int)
        out[side] = [str(int(dh[k])) for k in picks]
    return out

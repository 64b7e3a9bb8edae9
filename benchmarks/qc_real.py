"""The QC detectors on the real recordings of ``../shared/fixtures``, near their thresholds.

- VIVE tracks (``vive_libsurvive``), fused at 30 Hz frame times as ingest fuses them: each track's
  held jitter (``schemas.qc.jitter_held_mm``) against the 2 mm bound; on the handheld tracker (real
  hand motion), white jitter of 0.5x and 1.5x the bound over 1.5 s and position steps of 0.5x and
  1.5x ``JUMP_M``, each at ``REAL_TRIALS`` places, and the share flagged; the steps the jump
  detector finds on the raw (unfused) handheld poses, which hold real glitches.
- Webcam photos (``aruco_photos``): per photo, the exposure (in stops from the photo as taken)
  at which the exposure detector first calls it over- or under-exposed; the blur detector's ratio
  on a short clip of the photo (sub-pixel shifts) whose middle frames are darkened by one stop
  (no blur: the old raw Laplacian variance read that as 25 %, at the threshold) or blurred to
  0.5x / 1.5x of the threshold.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from curate import detect_image, detect_pose
from curate.image_pass import ImageStats, frame_measures
from schemas import qc as Q

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"
REAL_TRIALS = 40
TRACKS = {
    "still T20": ("haagh-tracking.rec.gz", "replay_T20"),
    "still KN0": ("haagh-tracking.rec.gz", "replay_KN0"),
    "handheld T20": ("nan_crash_windows.rec.gz", "T20"),
    "swung KN1": ("haagh-tracking.rec.gz", "replay_KN1"),
}


def _fused(name: str, device: str):
    from umi_ingest.fusion.fuse import clean_samples, fuse_tracker
    from umi_ingest.libsurvive import read_libsurvive

    t, T, trusted, _ = clean_samples(read_libsurvive(FIXTURES / "vive_libsurvive" / name)[device])
    frames = np.arange(t[0], t[-1], 33_333_333)
    fused = fuse_tracker(t, T, trusted, frames)
    return fused.T, fused.valid, Q.frame_rate_hz(frames), (t, T)


def _jitter_flagged(T, valid, fps) -> bool:
    return bool(Q.jitter_spans(Q.jitter_per_frame(T, valid, fps), fps))


def _jump_flagged(T, valid, k) -> bool:
    dp, dr = detect_pose._step_residuals(T, valid)
    return bool(((dp > Q.JUMP_M) | (dr > Q.FLIP_DEG))[max(0, k - 3) : k + 3].any())


def vive() -> dict:
    out: dict = {}
    for label, (name, device) in TRACKS.items():
        T, valid, fps, _ = _fused(name, device)
        j = Q.jitter_per_frame(T, valid, fps)
        out[label] = {"jitter_held_mm": round(Q.jitter_held_mm(j, fps), 3)}
    T, valid, fps, (t_raw, T_raw) = _fused(*TRACKS["handheld T20"])
    rng = np.random.default_rng(7)
    n, length = len(T), int(1.5 * fps)
    ok = [k for k in range(10, n - length - 10) if valid[k - 8 : k + length + 8].all()]
    starts = rng.choice(ok, REAL_TRIALS, replace=False)
    sweep: dict = {"jitter": {}, "pose_jump": {}}
    for x in (0.5, 1.5):
        hits_j = hits_p = 0
        for k in starts:
            noise = rng.normal(0, 1 / 3**0.5, (length, 3)) * x * Q.JITTER_MAX_MM * 1e-3
            Tj = T.copy()
            Tj[k : k + length, :3, 3] += noise
            hits_j += _jitter_flagged(Tj, valid, fps)
            d = rng.normal(size=3)
            Tp = T.copy()
            Tp[k:, :3, 3] += d / np.linalg.norm(d) * x * Q.JUMP_M
            hits_p += _jump_flagged(Tp, valid, int(k))
        sweep["jitter"][f"{x}x"] = hits_j / len(starts)
        sweep["pose_jump"][f"{x}x"] = hits_p / len(starts)
    dp, dr = detect_pose._step_residuals(T, valid)
    sweep["pose_jump"]["clean_fused_steps_flagged"] = int(
        ((dp > Q.JUMP_M) | (dr > Q.FLIP_DEG)).sum()
    )
    # The raw poses at 30 Hz (nearest sample): its real glitches, which fusion rejects.
    grid = np.arange(t_raw[0], t_raw[-1], 33_333_333)
    raw = T_raw[np.clip(np.searchsorted(t_raw, grid), 0, len(t_raw) - 1)]
    dp, dr = detect_pose._step_residuals(raw, np.ones(len(raw), bool))
    sweep["pose_jump"]["raw_glitch_steps_flagged"] = int(
        ((dp > Q.JUMP_M) | (dr > Q.FLIP_DEG)).sum()
    )
    out["handheld T20 injected"] = sweep
    return out


def _stats(frames: list[np.ndarray]) -> ImageStats:
    n = len(frames)
    cols = {k: np.full(n, np.nan) for k in ("sharpness", "brightness", "saturated", "p99")}
    for k, rgb in enumerate(frames):
        for name, v in frame_measures(Q.qc_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))).items():
            cols[name][k] = v
    nan3 = np.full((n, 1, 2), np.nan)
    return ImageStats(
        **cols,
        change=np.full(n, np.nan),
        dhash=np.zeros(n, np.uint64),
        flow_px=np.full(n, np.nan),
        flow_x=nan3,
        flow_u=nan3,
    )


def _clip(rgb: np.ndarray, n: int, rng) -> list[np.ndarray]:
    h, w = rgb.shape[:2]
    out = []
    for _ in range(n):
        M = np.float32([[1, 0, rng.uniform(-0.5, 0.5)], [0, 1, rng.uniform(-0.5, 0.5)]])
        out.append(cv2.warpAffine(rgb, M, (w, h), borderMode=cv2.BORDER_REFLECT))
    return out


def photos() -> dict:
    from qc_sweep import blur_length

    from umi_sim.render import _motion_blur

    files = sorted((FIXTURES / "aruco_photos").glob("*.jpg")) + sorted(
        (FIXTURES / "aruco_photos").glob("*.png")
    )
    rng = np.random.default_rng(3)
    out: dict = {}
    for f in files:
        rgb = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        row: dict = {}
        for kind, sign in (("over", 1), ("under", -1)):
            first = None
            for stops in np.arange(0.125, 4.01, 0.125):
                im = _stats([cv2.convertScaleAbs(rgb, alpha=2.0 ** (sign * stops))])
                over, under = detect_image.exposure_masks(im)
                if (over if kind == "over" else under)[0]:
                    first = float(stops)
                    break
            row[f"{kind}_flagged_from_stops"] = first
        clip = _clip(rgb, 30, rng)
        mid = range(10, 20)

        def ratio_in(frames, raw=False) -> float:
            im = _stats(frames)
            if raw:  # the statistic before contrast normalisation: Laplacian variance alone
                s = im.sharpness / np.nanpercentile(im.sharpness, detect_image.SHARP_REF_PCT)
                return float(np.median(s[10:20]))
            return float(np.median(detect_image.blur_ratio(im)[10:20]))

        dark = [cv2.convertScaleAbs(c, alpha=0.5) if k in mid else c for k, c in enumerate(clip)]
        row["one_stop_darker_ratio"] = round(ratio_in(dark), 3)
        row["one_stop_darker_ratio_raw_laplacian"] = round(ratio_in(dark, raw=True), 3)
        angle = float(rng.uniform(0, np.pi))
        for x in (0.5, 1.5):
            L = blur_length(clip[15], detect_image.BLUR_RATIO / x, angle)
            blurred = [_motion_blur(c, L, angle) if k in mid else c for k, c in enumerate(clip)]
            im = _stats(blurred)
            row[f"blur_{x}x_ratio"] = round(float(np.median(detect_image.blur_ratio(im)[10:20])), 3)
            row[f"blur_{x}x_flagged"] = bool(
                detect_image.blurred_spans(detect_image.blur_ratio(im))
            )
        out[f.name] = row
    return out


def measure() -> dict:
    if not FIXTURES.is_dir():
        return {"skipped": f"{FIXTURES} not present"}
    return {"vive": vive(), "photos": photos()}


def summary_lines(real: dict) -> list[str]:
    if "skipped" in real:
        return [real["skipped"]]
    lines = []
    for label, d in real["vive"].items():
        if "jitter_held_mm" in d:
            lines.append(f"VIVE {label}: held jitter {d['jitter_held_mm']:.2f} mm (bound 2)")
    inj = real["vive"]["handheld T20 injected"]
    lines.append(
        f"VIVE handheld + jitter: flagged {inj['jitter']['0.5x']:.2f} at 0.5x, "
        f"{inj['jitter']['1.5x']:.2f} at 1.5x; + step: {inj['pose_jump']['0.5x']:.2f} at 0.5x, "
        f"{inj['pose_jump']['1.5x']:.2f} at 1.5x; clean fused steps flagged "
        f"{inj['pose_jump']['clean_fused_steps_flagged']}, raw glitch steps flagged "
        f"{inj['pose_jump']['raw_glitch_steps_flagged']}"
    )
    ph = real["photos"].values()
    over = [p["over_flagged_from_stops"] for p in ph]
    under = [p["under_flagged_from_stops"] for p in ph]
    lines.append(
        f"photos ({len(over)}): over-exposed from +{min(over)}..+{max(over)} stops, "
        f"under from -{min(under)}..-{max(under)} stops (as taken)"
    )
    dark = [p["one_stop_darker_ratio"] for p in ph]
    raw = [p["one_stop_darker_ratio_raw_laplacian"] for p in ph]
    lines.append(
        f"photos one stop darker: blur ratio {min(dark):.2f}..{max(dark):.2f} "
        f"(raw Laplacian {min(raw):.2f}..{max(raw):.2f}; bound {detect_image.BLUR_RATIO})"
    )
    for x in (0.5, 1.5):
        r = [p[f"blur_{x}x_ratio"] for p in ph]
        k = sum(p[f"blur_{x}x_flagged"] for p in ph)
        lines.append(f"photos blurred {x}x: ratio {min(r):.2f}..{max(r):.2f}, flagged {k}/{len(r)}")
    return lines

"""Near-threshold sweeps of ``benchmarks/qc.py``: each detector's fault injected, in memory, into
copies of clean ingested episodes at severities in multiples of that detector's threshold
(``SEVERITIES``; 1 = at the threshold), and the share of injections its detector flags.

What severity x means per detector (the threshold's home in brackets):

- ``tracking_loss``: poses invalid for x * 0.4 s (``curate.detect_pose.LOSS_MIN_S``).
- ``pose_jump``: the position steps by x * 2 cm in a random direction at one frame (``JUMP_M``).
- ``jitter``: white isotropic noise of 3-D RMS x * 2 mm added over 1.5 s (``JITTER_MAX_MM``).
- ``yaw``: the gripper's heading held x * 40 deg off its usual heading for 0.5 s: the span turned
  about the vertical so that the median of its headings sits there (``YAW_DEG``).
- ``tag_detection``: finger tags missed in x * 10 % of the frames, drawn at random over the episode
  and bridged as ingest bridges them (``TAG_DETECTION_MIN`` = 90 % seen).
- ``gripper_stuck`` (per session and side): the width spans 3 mm / x over the whole session
  (``STUCK_SPAN_M``; a lower bound, so a smaller span is the worse fault).
- ``duplicate``: a copy of an episode (another session id, the same images) whose TCP path is
  offset by 5 mm / x (``TRACE_RMS_M``, a lower bound too).
- ``motion_blur``: 1 s of linear motion blur on one camera, the length chosen per frame so that the
  frame's Laplacian variance falls to 0.25 / x of the same frame unblurred (``BLUR_RATIO``): the
  truth the detector lacks, which compares the frame with the episode's other frames.
- ``exposure``: 1 s of one camera under-exposed by 2x stops (the detector's bound is two bits of
  signal lost) or over-exposed by x / 2 stops (its bound is half a stop too much light), on
  alternate episodes (``by_kind``); stops from a mid-grey exposure (mean 118, what auto-exposure
  aims at), one gain over the span.
- ``frozen_frames``: 1 s where one camera repeats one image, each repeat changed by noise until its
  mean absolute change on the QC copy is 0.2 / x grey levels (``FROZEN_CHANGE_GREY``), placed where
  that camera's gripper moves (a still camera may repeat its image).

``swapped_grippers`` has no severity (left and right are exchanged or not); benchmarks/qc.py
scores it as a fault only. The placement and the noise of each injection are drawn once per
episode and detector and only scaled with x, so the rates differ by severity alone. An injection
its detector cannot observe (no valid poses to jump, headings undefined where the gripper points
straight down, an idle hand for a stuck gripper, a camera that never moves for a freeze) is
counted apart as ``unobservable``.
"""

from __future__ import annotations

import copy
from collections import defaultdict
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from curate import detect_duplicate, detect_gripper, detect_image, detect_pose
from curate.episode_view import EpisodeView
from curate.image_pass import ImageStats, frame_measures
from schemas import qc as Q
from schemas.episode_read import iter_camera_frames
from umi_sim.render import _motion_blur

SEVERITIES = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 4.0)
SLACK = 3
POSE_SWEEPS = ("tracking_loss", "pose_jump", "jitter", "yaw", "tag_detection")
IMAGE_SWEEPS = ("motion_blur", "exposure", "frozen_frames")
CATALOG_SWEEPS = ("gripper_stuck", "duplicate")
SWEPT = (*POSE_SWEEPS, *IMAGE_SWEEPS, *CATALOG_SWEEPS)
IMAGE_SPAN_S = 1.0
MID_GREY = 118.0  # what auto-exposure aims a mean grey level at (curate.detect_image)


@dataclass
class Sweeps:
    """Per detector and severity: [flagged, observable injections], and the unobservable ones."""

    hits: dict = field(default_factory=lambda: defaultdict(lambda: defaultdict(lambda: [0, 0])))
    kinds: dict = field(default_factory=lambda: defaultdict(lambda: [0, 0]))  # (det, kind, x)
    unobservable: dict = field(default_factory=lambda: defaultdict(int))

    def add(self, det: str, x: float, hit: bool, kind: str = "") -> None:
        self.hits[det][x][0] += bool(hit)
        self.hits[det][x][1] += 1
        if kind:
            self.kinds[(det, kind, x)][0] += bool(hit)
            self.kinds[(det, kind, x)][1] += 1

    def state(self) -> dict:
        """Plain counts (to hand from a worker process back to the parent)."""
        return {
            "hits": {d: {x: list(v) for x, v in xs.items()} for d, xs in self.hits.items()},
            "kinds": [[k, list(v)] for k, v in self.kinds.items()],
            "unobservable": dict(self.unobservable),
        }

    def merge(self, state: dict) -> None:
        # Severities may come back as JSON keys (strings).
        for d, xs in state["hits"].items():
            for x, (f, n) in xs.items():
                self.hits[d][float(x)][0] += f
                self.hits[d][float(x)][1] += n
        for (d, kind, x), (f, n) in state["kinds"]:
            self.kinds[(d, kind, float(x))][0] += f
            self.kinds[(d, kind, float(x))][1] += n
        for d, n in state["unobservable"].items():
            self.unobservable[d] += n

    def table(self) -> dict[str, list[dict]]:
        out = {}
        for det in SWEPT:
            rows = []
            for x in SEVERITIES:
                f, n = self.hits[det][x]
                row = {"severity_x": x, "detection_rate": f / n if n else None, "injections": n}
                kinds = sorted({k for d, k, _ in self.kinds if d == det})
                if kinds:
                    row["by_kind"] = {
                        k: self.kinds[(det, k, x)][0] / max(1, self.kinds[(det, k, x)][1])
                        for k in kinds
                    }
                rows.append(row)
            out[det] = rows
        return out


def overlaps(flags, det: str, s: int, e: int) -> bool:
    """A flag of detector ``det`` on frames ``s..e`` (within ``SLACK`` frames): the fault found."""
    return any(
        f.detector == det and f.frame_start < e + SLACK and f.frame_end > s - SLACK for f in flags
    )


def clone(view: EpisodeView) -> EpisodeView:
    """A copy of ``view`` whose arrays may be damaged (image statistics shared)."""
    return EpisodeView(copy.deepcopy(view.episode), dict(view.row), None, dict(view._images))


def _rng(episode_index: int, det: str) -> np.random.Generator:
    return np.random.default_rng([episode_index, SWEPT.index(det), 2025])


def _valid_start(valid: np.ndarray, length: int, rng, margin: int = 8) -> int | None:
    """A start k with poses valid over ``k - margin .. k + length + margin``."""
    n = len(valid)
    ok = [
        k
        for k in range(margin, n - length - margin)
        if valid[k - margin : k + length + margin].all()
    ]
    return int(rng.choice(ok)) if ok else None


def sweep_pose(view: EpisodeView, index: int, sweeps: Sweeps) -> None:
    fps, n = view.fps, view.n
    sides = list(view.episode.arms)
    for det in POSE_SWEEPS:
        rng = _rng(index, det)
        side = sides[int(rng.integers(len(sides)))]
        arm0 = view.episode.arms[side]
        if det == "tag_detection":
            if arm0.width_gap_ms is None:
                sweeps.unobservable[det] += len(SEVERITIES)
                continue
            order = rng.permutation(n)
            for x in SEVERITIES:
                v = clone(view)
                gap = v.episode.arms[side].width_gap_ms
                missed = order[: int(round(x * (1 - Q.TAG_DETECTION_MIN) * n))]
                gap[missed] = np.maximum(np.nan_to_num(gap[missed]), 1000.0 / fps)
                sweeps.add(det, x, overlaps(detect_gripper.tag_detection(v), det, 0, n))
            continue
        length = {
            "tracking_loss": int(round(max(SEVERITIES) * detect_pose.LOSS_MIN_S * fps)),
            "pose_jump": 1,
            "jitter": int(round(1.5 * fps)),
            "yaw": int(round(0.5 * fps)),
        }[det]
        k = _valid_start(arm0.pose_valid, length, rng)
        if k is None:
            sweeps.unobservable[det] += len(SEVERITIES)
            continue
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        noise = rng.normal(0, 1 / 3**0.5, (length, 3))
        sign = rng.choice([-1.0, 1.0])
        if det == "yaw":
            up = view.world_up()
            y = detect_pose.yaw_deg(arm0.T_world_tcp, arm0.pose_valid, up)[k : k + length]
            if np.isfinite(y).sum() < length / 2:
                sweeps.unobservable[det] += len(SEVERITIES)
                continue
        for x in SEVERITIES:
            v = clone(view)
            arm = v.episode.arms[side]
            if det == "tracking_loss":
                loss = int(round(x * detect_pose.LOSS_MIN_S * fps))
                arm.pose_valid[k : k + loss] = False
                s, e = k, k + loss
                flags = detect_pose.tracking_loss(v)
            elif det == "pose_jump":
                arm.T_world_tcp[k:, :3, 3] += direction * x * Q.JUMP_M
                s, e = k - 1, k + 1
                flags = detect_pose.pose_jump(v)
            elif det == "jitter":
                arm.T_world_tcp[k : k + length, :3, 3] += noise * x * Q.JITTER_MAX_MM * 1e-3
                s, e = k, k + length
                flags = detect_pose.jitter(v)
            else:
                a = np.deg2rad(sign * x * detect_pose.YAW_DEG - np.nanmedian(y))
                turn = Rotation.from_rotvec(up * a).as_matrix()
                arm.T_world_tcp[k : k + length, :3, :3] = (
                    turn @ arm.T_world_tcp[k : k + length, :3, :3]
                )
                s, e = k, k + length
                flags = detect_pose.yaw(v)
            sweeps.add(det, x, overlaps(flags, det, s, e))


def sweep_catalog(session: list[EpisodeView], index: int, sweeps: Sweeps) -> None:
    """Stuck gripper per side of one session, and a near copy of each of its episodes."""
    rng = _rng(index, "gripper_stuck")
    sides = sorted({s for v in session for s in v.episode.arms})
    for side in sides:
        path = sum(
            detect_gripper.gripper_features(v).get(side, {}).get("path_m", 0) for v in session
        )
        if path < detect_gripper.STUCK_MIN_PATH_M:
            sweeps.unobservable["gripper_stuck"] += len(SEVERITIES)
            continue
        base = float(rng.uniform(0.01, 0.08))
        draws = [rng.random(v.n) for v in session]
        for x in SEVERITIES:
            span = detect_gripper.STUCK_SPAN_M / x
            feats = {}
            for v, r in zip(session, draws, strict=True):
                c = clone(v)
                arm = c.episode.arms.get(side)
                if arm is not None:
                    ok = arm.width_valid
                    lo, hi = np.percentile(r[ok], 1), np.percentile(r[ok], 99)
                    # Each episode's width spans exactly ``span`` between its 1st and 99th pct.
                    arm.width_m[ok] = base + span * (r[ok] - lo) / max(hi - lo, 1e-9)
                feats[c.episode_id] = {
                    "session_id": "s",
                    "gripper": detect_gripper.gripper_features(c),
                }
            flagged = detect_gripper.gripper_stuck(feats)
            hit = any(side in f.reason for fl in flagged.values() for f in fl)
            sweeps.add("gripper_stuck", x, hit)
    for j, v in enumerate(session):
        rng = _rng(index * 1000 + j, "duplicate")
        feats = {"trace": detect_duplicate.trace_feature(v), "frames": v.n, "session_id": "a"}
        feats["image"] = {s: ["0"] * 8 for s in v.episode.cameras}  # the same images
        dirs = {s: rng.normal(size=3) for s in feats["trace"]}
        for x in SEVERITIES:
            off = detect_duplicate.TRACE_RMS_M / x
            twin = copy.deepcopy(feats)
            twin["session_id"] = "b"
            for s, pts in twin["trace"].items():
                d = dirs[s] / np.linalg.norm(dirs[s]) * off
                twin["trace"][s] = [None if p is None else list(np.add(p, d)) for p in pts]
            flagged = detect_duplicate.duplicates({"orig": feats, "copy": twin})
            sweeps.add("duplicate", x, bool(flagged.get("copy")))


def _measure(rgb: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    small = Q.qc_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    return small, frame_measures(small)


def _sharpness(rgb: np.ndarray) -> float:
    return _measure(rgb)[1]["sharpness"]


def blur_length(rgb: np.ndarray, ratio: float, angle: float) -> float:
    """The motion-blur length (px) along ``angle`` that lowers the sharpness of ``rgb`` to ``ratio``
    of its own (bisection; the longest tried when even that is not enough)."""
    if ratio >= 1:
        return 0.0
    target = ratio * _sharpness(rgb)
    lo, hi = 0.0, 0.3 * rgb.shape[1]
    if _sharpness(_motion_blur(rgb, hi, angle)) > target:
        return hi
    for _ in range(12):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _sharpness(_motion_blur(rgb, mid, angle)) > target else (lo, mid)
    return hi


def _noisy(img: np.ndarray, sigma: float, field_: np.ndarray) -> np.ndarray:
    return np.clip(img + sigma * field_, 0, 255).round().astype(np.uint8)


def repeat_noise(frozen: np.ndarray, change: float, rng) -> tuple[float, float]:
    """Noise levels (grey levels) that make a repeat of ``frozen`` differ by ``change`` on the QC
    copy: from the clean image (the first repeat), and from another noisy repeat (the later ones)."""
    f1, f2 = (rng.normal(size=frozen.shape).astype(np.float32) for _ in range(2))
    clean = _measure(frozen)[0]

    def solve(differ) -> float:
        lo, hi = 0.0, 20.0
        for _ in range(12):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if differ(mid) < change else (lo, mid)
        return lo

    first = solve(lambda s: Q.frame_change(clean, _measure(_noisy(frozen, s, f1))[0]))
    later = solve(
        lambda s: Q.frame_change(
            _measure(_noisy(frozen, s, f1))[0], _measure(_noisy(frozen, s, f2))[0]
        )
    )
    return first, later


def _restat(base: ImageStats, frames: dict, smalls: dict, s: int, e: int, faulted: dict):
    """``base`` with the frames ``s..e`` replaced by ``faulted`` (and the change after them)."""
    arrays = {
        k: getattr(base, k).copy()
        for k in ("sharpness", "brightness", "saturated", "p99", "change")
    }
    prev = smalls.get(s - 1)
    for k in range(s, e):
        small, m = _measure(faulted[k])
        for name, value in m.items():
            arrays[name][k] = value
        if prev is not None:
            arrays["change"][k] = Q.frame_change(prev, small)
        prev = small
    if e in smalls and prev is not None:
        arrays["change"][e] = Q.frame_change(prev, smalls[e])
    return replace(base, **arrays)


class FrameKeeper:
    """A frame hook that keeps camera ``side``'s decoded frames (the sweep's second look at them
    costs no second decode)."""

    def __init__(self, side: str):
        self.side, self.frames = side, {}

    def __call__(self, side: str, k: int, rgb: np.ndarray) -> np.ndarray:
        if side == self.side:
            self.frames[k] = rgb
        return rgb


def swept_camera(cameras, index: int) -> str:
    cams = sorted(cameras)
    return cams[index % len(cams)] if cams else ""


def sweep_images(view: EpisodeView, index: int, sweeps: Sweeps, frames: dict | None = None) -> None:
    """Image faults on camera :func:`swept_camera` (``frames``: its decoded frames, if kept)."""
    cam = swept_camera(view.episode.cameras, index)
    if not cam:
        return
    fps, n = view.fps, view.n
    if frames is None:
        frames = dict(iter_camera_frames(view.episode.path, cam, view.t_ns))
    smalls = {k: _measure(f)[0] for k, f in frames.items()}
    base = view.images(cam)
    length = min(int(round(IMAGE_SPAN_S * fps)), n - 12)
    arm = view.episode.arms.get(cam)
    moved = Q.moved(arm.T_world_tcp) if arm is not None else np.zeros(n, bool)
    for det in IMAGE_SWEEPS:
        rng = _rng(index, det)
        starts = list(range(5, n - length - 5))
        if det == "frozen_frames":
            starts = [k for k in starts if moved[k : k + length].sum() >= length // 2]
        if (
            length < detect_image.MIN_FRAMES
            or not starts
            or any(k not in frames for k in range(starts[0], starts[-1] + length))
        ):
            sweeps.unobservable[det] += len(SEVERITIES)
            continue
        s = int(rng.choice(starts))
        e = s + length
        angle = float(rng.uniform(0, np.pi))
        kind = ("under", "over")[index % 2]
        for x in SEVERITIES:
            noise_rng = np.random.default_rng([index, 7])
            faulted = {}
            if det == "motion_blur":
                L = blur_length(frames[s + length // 2], detect_image.BLUR_RATIO / x, angle)
                faulted = {
                    k: _motion_blur(frames[k], L, angle) if L else frames[k] for k in range(s, e)
                }
            elif det == "exposure":
                # Stops from a mid-grey exposure (what auto-exposure aims at), not from the
                # recorded one: a scene recorded bright is nearer over-exposure already.
                mean = float(np.median([_measure(frames[k])[1]["brightness"] for k in range(s, e)]))
                stops = -2.0 * x if kind == "under" else x / 2
                gain = MID_GREY / max(mean, 1.0) * 2.0**stops
                faulted = {k: cv2.convertScaleAbs(frames[k], alpha=gain) for k in range(s, e)}
            else:
                first, later = repeat_noise(frames[s], Q.FROZEN_CHANGE_GREY / x, noise_rng)
                faulted[s] = frames[s]
                for k in range(s + 1, e):
                    f_ = noise_rng.normal(size=frames[s].shape).astype(np.float32)
                    faulted[k] = _noisy(frames[s], first if k == s + 1 else later, f_)
            v = clone(view)
            v._images[cam] = _restat(base, frames, smalls, s, e, faulted)
            fn = {
                "motion_blur": detect_image.motion_blur,
                "exposure": detect_image.exposure,
                "frozen_frames": detect_image.frozen_frames,
            }[det]
            sweeps.add(det, x, overlaps(fn(v), det, s, e), kind if det == "exposure" else "")

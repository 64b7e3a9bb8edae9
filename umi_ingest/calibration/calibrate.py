"""``umi calibrate``: each gripper's tracker-to-camera and tracker-to-TCP extrinsics from a
calibration recording (``purpose: calibration``), checked on held-out windows, then written into a
session.json with its hash.

Conventions: poses are 4x4 ``T_parent_child`` (:mod:`schemas.poses`), metres and radians inside;
residuals are reported in millimetres and degrees, as session.json holds them. Frames:
``tracker`` (the gripper's VIVE tracker), ``camera`` (its wrist camera, OpenCV optical frame),
``tcp`` (between the fingertips, axes as the camera's: x right, y down, z along the approach),
``base`` (the static reference tracker's frame, or OpenVR's universe when there is none),
``board`` (the ChArUco board, :mod:`schemas.charuco`).

Per gripper:

1. still windows of the gripper tracker (:mod:`umi_ingest.calibration.still`), each a glitch-proof median,
   taken relative to the static reference over the same window (so that a universe shift
   between windows changes nothing);
2. the camera frames whose exposure lies inside a window whatever the camera latency (0 to
   ``max_latency_s``, or the calibrated ``clock_offsets`` +- 5 ms), and the board's pose in them
   (:mod:`umi_ingest.calibration.board`). Only still windows are used, so the latency need not be known;
3. windows that saw the board: hand-eye calibration (:mod:`umi_ingest.calibration.handeye`) on a random
   ``1 - holdout`` of them; held-out residual = RMS over the other windows of how far the implied
   board ``A X B`` lies from the training board: at its centre (mm) and in angle (degrees);
4. the other windows: the pivots about the divot, found by RANSAC (:mod:`umi_ingest.calibration.pivot`) with a
   gate five times the acceptance limit, so that it sorts pivots from other poses without deciding
   acceptance; the tip by least squares on a random ``1 - holdout``, held-out residual RMS (mm);
5. ``T_tracker_tcp = [R_tracker_camera @ R_camera_tcp | tip]``: a pivot finds the TCP point
   only; its orientation relative to the camera is fixed by the gripper's design.

A gripper is accepted when ``residual_mm`` (the worse of the hand-eye and the pivot) is at most
2 mm and ``residual_deg`` at most 1 degree: the FastUMI VIVE fork's rule
(``schemas/external_v1.md`` section 1).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from schemas.atomic import write_text_atomic
from schemas.charuco import DEFAULT_BOARD, CharucoSpec
from schemas.errors import UserError
from schemas.intrinsics import Intrinsics
from schemas.poses import invert_T, make_T
from schemas.raw_logs import read_timestamps_csv, read_tracker_log
from schemas.session import SESSION_FILE, calibration_hash, load_session
from umi_ingest.calibration.board import (
    BoardView,
    board_view,
    decode_gray_frames,
    detect_corners,
)
from umi_ingest.calibration.handeye import board_errors, fit_hand_eye
from umi_ingest.calibration.pivot import pivot_inliers, pivot_residuals, solve_pivot
from umi_ingest.calibration.still import StillWindow, find_still_windows, robust_pose, trusted_poses

__all__ = [
    "ACCEPT_MM",
    "ACCEPT_DEG",
    "NOMINAL_R_CAMERA_TCP",
    "HandEyeReport",
    "PivotReport",
    "GripperCalibration",
    "CalibrationResult",
    "CalibrationRejected",
    "calibrate_session",
    "write_calibration",
]

ACCEPT_MM = 2.0
ACCEPT_DEG = 1.0
# Our gripper's camera mount looks 6 degrees further down than the fingers point: the camera
# frame is the TCP frame turned by -6 degrees about x (R_tcp_camera), so R_camera_tcp = Rx(+6).
NOMINAL_R_CAMERA_TCP = Rotation.from_rotvec([np.deg2rad(6.0), 0.0, 0.0]).as_matrix()
# Without a calibrated offset, a camera frame reaches the host at most this late: UMI's rigs had
# about 0.1 s (``schemas/external_v1.md`` section 1).
MAX_LATENCY_S = 0.15
CALIBRATED_LATENCY_SLACK_S = 0.005
# Enough windows that two are held out and one bad window cannot carry the fit; orientations
# spread about at least two axes, or a hand-eye / pivot solution is ill-conditioned.
MIN_BOARD_WINDOWS = 10
MIN_PIVOT_WINDOWS = 8
MIN_SPREAD_DEG = 5.0
# Pivot windows are told from other still poses by a gate far above the acceptance limit.
PIVOT_GATE_MM = 5 * ACCEPT_MM
FRAMES_PER_WINDOW = 6
MIN_FRAMES_PER_WINDOW = 3
MIN_REFERENCE_SAMPLES = 10


class NotCalibrationInput(UserError, ValueError):
    """A recording that is not a calibration recording, or options that do not fit it."""


class CalibrationRejected(UserError, ValueError):
    """A calibration that did not pass was asked to be written."""


@dataclass(frozen=True)
class HandEyeReport:
    method: str  # cv2.calibrateHandEye method the solution came from (+refined)
    n_train: int
    n_test: int
    train_rms_mm: float
    train_rms_deg: float
    heldout_rms_mm: float
    heldout_rms_deg: float
    heldout_max_mm: float
    heldout_max_deg: float


@dataclass(frozen=True)
class PivotReport:
    n_train: int
    n_test: int
    n_other: int  # still windows that neither saw the board nor pivoted about the tip
    train_rms_mm: float
    heldout_rms_mm: float
    heldout_max_mm: float
    tip_tracker_m: np.ndarray  # (3,) the TCP point in the tracker frame
    pivot_base_m: np.ndarray  # (3,) the divot in the base frame


@dataclass(frozen=True)
class GripperCalibration:
    side: str
    tracker_serial: str
    camera: str
    n_still_windows: int
    T_tracker_camera: np.ndarray | None
    T_tracker_tcp: np.ndarray | None
    residual_mm: float  # held-out, NaN when not computed
    residual_deg: float
    accepted: bool
    reasons: tuple[str, ...] = ()
    hand_eye: HandEyeReport | None = None
    pivot: PivotReport | None = None

    @property
    def reason(self) -> str | None:
        """Why it was rejected, or None when accepted."""
        return "; ".join(self.reasons) if self.reasons else None

    @property
    def calibration_hash(self) -> str | None:
        if self.T_tracker_tcp is None or self.T_tracker_camera is None:
            return None
        return calibration_hash(self.T_tracker_tcp, self.T_tracker_camera)


@dataclass(frozen=True)
class CalibrationResult:
    session_dir: Path
    session_id: str
    grippers: dict[str, GripperCalibration] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return bool(self.grippers) and all(g.accepted for g in self.grippers.values())

    @property
    def reason(self) -> str | None:
        """Every rejected gripper's reason, or None when all were accepted."""
        if not self.grippers:
            return "no gripper was calibrated"
        out = [f"{s}: {g.reason}" for s, g in self.grippers.items() if not g.accepted]
        return "; ".join(out) or None


# --------------------------------------------------------------------------------------------
# Calibration


def calibrate_session(
    session_dir: str | os.PathLike,
    *,
    holdout: float = 0.2,
    seed: int = 0,
    board: CharucoSpec = DEFAULT_BOARD,
    R_camera_tcp: np.ndarray = NOMINAL_R_CAMERA_TCP,
    max_latency_s: float = MAX_LATENCY_S,
    sides: Sequence[str] | None = None,
) -> CalibrationResult:
    """Calibrate every gripper of a calibration recording (or those in ``sides``).

    ``holdout``: fraction of windows held out (at least 2); ``seed`` makes the split and RANSAC
    deterministic. ``board``: the printed board. ``R_camera_tcp``: the TCP frame's orientation in
    the camera frame, a constant of the gripper design (default: ours, ``NOMINAL_R_CAMERA_TCP``).
    Raises :class:`~schemas.problems.ValidationError` when the session itself does not validate,
    :class:`NotCalibrationInput` when it is not a calibration recording (``purpose``); a
    calibration recording that cannot be calibrated gives a rejected result with its reasons.
    """
    if not 0.0 < holdout <= 0.5:
        raise NotCalibrationInput(f"holdout must be in (0, 0.5], got {holdout}")
    session_dir = Path(session_dir)
    doc = load_session(session_dir)
    if doc.get("purpose") != "calibration":
        raise NotCalibrationInput(
            f"{session_dir / SESSION_FILE}: not a calibration recording (purpose is "
            f"{doc.get('purpose', 'demonstration')!r}, not 'calibration'): record the gripper "
            "held still at a ChArUco board and pivoting in the divot (`umi simulate --calibration` "
            "writes one)"
        )
    trackers = {t["role"]: t for t in doc["trackers"]}
    reference = None
    if "static_reference" in trackers:
        ref_log = read_tracker_log(session_dir / trackers["static_reference"]["pose_log"])
        reference = trusted_poses(ref_log)
    present = {c["side"] for c in doc["cameras"]}
    wanted = present if sides is None else set(sides)
    if not wanted <= present:
        raise NotCalibrationInput(
            f"no camera for side(s) {sorted(wanted - present)} in {session_dir}"
        )
    result: dict[str, GripperCalibration] = {}
    for camera in doc["cameras"]:
        side = camera["side"]
        tracker = trackers.get(f"{side}_gripper")
        if side not in wanted or tracker is None:
            continue
        latency = _latency_range(doc, camera["name"], max_latency_s)
        rng = np.random.default_rng([seed, 0 if side == "right" else 1])
        result[side] = _calibrate_gripper(
            session_dir,
            camera,
            tracker,
            reference,
            latency=latency,
            board=board,
            R_camera_tcp=R_camera_tcp,
            holdout=holdout,
            rng=rng,
        )
    return CalibrationResult(session_dir, doc["session_id"], result)


def _latency_range(doc: dict, camera: str, max_latency_s: float) -> tuple[int, int]:
    """(min, max) ns by which a frame's host stamp may follow its exposure."""
    offset = doc.get("clock_offsets", {}).get(camera)
    if offset is not None:
        slack = int(CALIBRATED_LATENCY_SLACK_S * 1e9)
        return offset["offset_ns"] - slack, offset["offset_ns"] + slack
    return 0, int(max_latency_s * 1e9)


def _split(n: int, holdout: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n_test = max(2, int(round(holdout * n)))
    order = rng.permutation(n)
    return np.sort(order[n_test:]), np.sort(order[:n_test])


def _orientation_spread_deg(R: np.ndarray) -> float:
    """RMS spread (deg) of orientations about their second principal axis."""
    mean = Rotation.from_matrix(R).mean()
    rv = (mean.inv() * Rotation.from_matrix(R)).as_rotvec()
    s = np.linalg.svd(rv - rv.mean(axis=0), compute_uv=False) / np.sqrt(len(R))
    return float(np.rad2deg(s[1])) if len(s) > 1 else 0.0


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


_Poses = tuple[np.ndarray, np.ndarray]  # (host_time_ns (N,), T (N, 4, 4))


@dataclass
class _Window:
    still: StillWindow
    T_base_tracker: np.ndarray


def _windows(session_dir: Path, tracker: dict, reference: _Poses | None) -> list[_Window]:
    t, T = trusted_poses(read_tracker_log(session_dir / tracker["pose_log"]))
    out = []
    for w in find_still_windows(t, T):
        T_base_universe = np.eye(4)
        if reference is not None:
            inside = (reference[0] >= w.t_start_ns) & (reference[0] < w.t_end_ns)
            if inside.sum() < MIN_REFERENCE_SAMPLES:
                continue  # the reference was not tracked: this window has no base pose
            T_base_universe = invert_T(robust_pose(reference[1][inside])[0])
        out.append(_Window(w, T_base_universe @ w.T))
    return out


def _board_views(
    session_dir: Path,
    camera: dict,
    windows: list[_Window],
    latency: tuple[int, int],
    board: CharucoSpec,
) -> list[BoardView | None]:
    """The board as seen in each window (None where it was not)."""
    ts = read_timestamps_csv(session_dir / camera["timestamps_file"])
    picks: list[np.ndarray] = []
    for w in windows:
        lo, hi = w.still.t_start_ns + latency[1], w.still.t_end_ns + latency[0]
        rows = np.flatnonzero((ts.host_time_ns >= lo) & (ts.host_time_ns <= hi))
        if len(rows) > FRAMES_PER_WINDOW:
            rows = rows[np.round(np.linspace(0, len(rows) - 1, FRAMES_PER_WINDOW)).astype(int)]
        picks.append(ts.frame_index[rows])
    wanted = [i for idx in picks for i in idx.tolist()]
    frames = decode_gray_frames(session_dir / camera["video_file"], wanted)
    detector = cv2.aruco.CharucoDetector(board.cv_board())
    model = Intrinsics.from_json(camera["intrinsics"], f"{camera['name']}: intrinsics")
    views: list[BoardView | None] = []
    for idx in picks:
        images = [frames[i] for i in idx.tolist() if i in frames]
        if len(images) < MIN_FRAMES_PER_WINDOW:
            views.append(None)
            continue
        found = [d for d in (detect_corners(detector, g) for g in images) if d is not None]
        # A board seen in under half the frames was at the edge of the view or blurred.
        ok = len(found) >= max(MIN_FRAMES_PER_WINDOW, 0.5 * len(images))
        views.append(board_view(found, board, model) if ok else None)
    return views


def _calibrate_gripper(
    session_dir: Path,
    camera: dict,
    tracker: dict,
    reference: _Poses | None,
    *,
    latency: tuple[int, int],
    board: CharucoSpec,
    R_camera_tcp: np.ndarray,
    holdout: float,
    rng: np.random.Generator,
) -> GripperCalibration:
    side = camera["side"]
    windows = _windows(session_dir, tracker, reference)
    views = _board_views(session_dir, camera, windows, latency, board) if windows else []
    reasons: list[str] = []

    seen = [i for i, v in enumerate(views) if v is not None]
    hand_eye, X = _hand_eye(
        windows, views, seen, camera, board, holdout=holdout, rng=rng, reasons=reasons
    )
    others = [i for i in range(len(windows)) if views[i] is None]
    pivot = _pivot(windows, others, holdout, rng, reasons)

    T_tcp = None
    if X is not None and pivot is not None:
        T_tcp = make_T(X[:3, :3] @ R_camera_tcp, pivot.tip_tracker_m)
    parts_mm = [r.heldout_rms_mm for r in (hand_eye, pivot) if r is not None]
    residual_mm = max(parts_mm) if parts_mm else np.nan
    residual_deg = hand_eye.heldout_rms_deg if hand_eye else np.nan
    if hand_eye and not hand_eye.heldout_rms_mm <= ACCEPT_MM:
        reasons.append(
            f"hand-eye held-out residual {hand_eye.heldout_rms_mm:.2f} mm > {ACCEPT_MM:g} mm"
        )
    if hand_eye and not hand_eye.heldout_rms_deg <= ACCEPT_DEG:
        reasons.append(
            f"hand-eye held-out residual {hand_eye.heldout_rms_deg:.2f} deg > {ACCEPT_DEG:g} deg"
        )
    if pivot and not pivot.heldout_rms_mm <= ACCEPT_MM:
        reasons.append(f"pivot held-out residual {pivot.heldout_rms_mm:.2f} mm > {ACCEPT_MM:g} mm")
    return GripperCalibration(
        side=side,
        tracker_serial=tracker["serial"],
        camera=camera["name"],
        n_still_windows=len(windows),
        T_tracker_camera=X,
        T_tracker_tcp=T_tcp,
        residual_mm=float(residual_mm),
        residual_deg=float(residual_deg),
        accepted=not reasons and T_tcp is not None,
        reasons=tuple(reasons),
        hand_eye=hand_eye,
        pivot=pivot,
    )


def _hand_eye(
    windows: list[_Window],
    views: list[BoardView | None],
    seen: list[int],
    camera: dict,
    board: CharucoSpec,
    *,
    holdout: float,
    rng: np.random.Generator,
    reasons: list[str],
) -> tuple[HandEyeReport | None, np.ndarray | None]:
    """Hand-eye on the windows ``seen`` (that saw the board); reasons appended when it cannot."""
    if len(seen) < MIN_BOARD_WINDOWS:
        reasons.append(
            f"the board was seen in {len(seen)} of {len(windows)} still windows, need at least "
            f"{MIN_BOARD_WINDOWS}: hold the gripper still (about 1 s) at more poses looking at it"
        )
        return None, None
    A = np.stack([windows[i].T_base_tracker for i in seen])
    seen_views = [v for i in seen if (v := views[i]) is not None]  # seen: views not None
    spread = _orientation_spread_deg(A[:, :3, :3])
    if spread < MIN_SPREAD_DEG:
        reasons.append(
            f"board views differ by only {spread:.1f} deg about their second axis, need at least "
            f"{MIN_SPREAD_DEG:g}: tilt and roll the gripper more between poses"
        )
        return None, None
    train, test = _split(len(seen), holdout, rng)
    K = Intrinsics.from_json(camera["intrinsics"]).K
    scale = (ACCEPT_MM / 1000.0, np.deg2rad(ACCEPT_DEG))
    fit = fit_hand_eye(A[train], [seen_views[i] for i in train], K, board, scale)
    if fit is None:
        reasons.append("cv2.calibrateHandEye found no solution")
        return None, None
    B = np.stack([v.T_camera_board for v in seen_views])
    d, a = board_errors(A[test], fit.X, B[test], fit.Y, board.centre_board)
    report = HandEyeReport(
        method=fit.method,
        n_train=len(train),
        n_test=len(test),
        train_rms_mm=fit.train_rms_m * 1000.0,
        train_rms_deg=float(np.rad2deg(fit.train_rms_rad)),
        heldout_rms_mm=_rms(d) * 1000.0,
        heldout_rms_deg=float(np.rad2deg(_rms(a))),
        heldout_max_mm=float(d.max()) * 1000.0,
        heldout_max_deg=float(np.rad2deg(a.max())),
    )
    return report, fit.X


def _pivot(
    windows: list[_Window],
    others: list[int],
    holdout: float,
    rng: np.random.Generator,
    reasons: list[str],
) -> PivotReport | None:
    """Pivot calibration on those of the windows ``others`` that pivot about one tip."""
    T = np.stack([windows[i].T_base_tracker for i in others]) if others else np.zeros((0, 4, 4))
    inliers = pivot_inliers(T, PIVOT_GATE_MM / 1000.0, rng)
    n = int(inliers.sum())
    if n < MIN_PIVOT_WINDOWS:
        reasons.append(
            f"found {n} pivot windows (still poses about one tip point within "
            f"{PIVOT_GATE_MM:g} mm), need at least {MIN_PIVOT_WINDOWS}: pivot the fingertips in "
            "the divot through more orientations"
        )
        return None
    P = T[inliers]
    spread = _orientation_spread_deg(P[:, :3, :3])
    if spread < MIN_SPREAD_DEG:
        reasons.append(
            f"pivot orientations differ by only {spread:.1f} deg about their second axis, need at "
            f"least {MIN_SPREAD_DEG:g}: tilt the gripper in more directions about the divot"
        )
        return None
    train, test = _split(n, holdout, rng)
    tip, point = solve_pivot(P[train])
    r_train = pivot_residuals(P[train], tip, point)
    r_test = pivot_residuals(P[test], tip, point)
    return PivotReport(
        n_train=len(train),
        n_test=len(test),
        n_other=len(others) - n,
        train_rms_mm=_rms(r_train) * 1000.0,
        heldout_rms_mm=_rms(r_test) * 1000.0,
        heldout_max_mm=float(r_test.max()) * 1000.0,
        tip_tracker_m=tip,
        pivot_base_m=point,
    )


# --------------------------------------------------------------------------------------------
# Writing


def write_calibration(
    session: str | os.PathLike, result: CalibrationResult, *, force: bool = False
) -> Path:
    """Write ``result``'s extrinsics into a session.json (``session`` is the file or its folder).

    Each calibrated gripper's tracker (found by role, and it must be the same serial that was
    calibrated) gets ``extrinsics``: both matrices, ``calibration_hash``, and the held-out
    ``residual_mm`` / ``residual_deg``. The file is replaced atomically
    (:mod:`schemas.atomic`); the rest of the document is kept as it was. Raises
    :class:`CalibrationRejected` for a rejected calibration unless ``force`` (which then writes
    every gripper that has matrices, with its residuals) and for a tracker serial mismatch.
    Returns the path written.
    """
    path = Path(session)
    if path.is_dir():
        path = path / SESSION_FILE
    if not result.accepted and not force:
        raise CalibrationRejected(f"calibration rejected, not written: {result.reason}")
    doc = json.loads(path.read_text(encoding="utf-8"))
    trackers = {t.get("role"): t for t in doc.get("trackers", []) if isinstance(t, dict)}
    written = 0
    for side, g in result.grippers.items():
        if g.T_tracker_camera is None or g.T_tracker_tcp is None:
            continue
        tracker = trackers.get(f"{side}_gripper")
        if tracker is None:
            raise CalibrationRejected(f"{path}: no tracker has the role {side}_gripper")
        if tracker.get("serial") != g.tracker_serial and not force:
            raise CalibrationRejected(
                f"{path}: the {side}_gripper tracker is {tracker.get('serial')}, but the "
                f"calibration is of {g.tracker_serial}: extrinsics belong to one tracker mount"
            )
        extrinsics = {
            "T_tracker_tcp": g.T_tracker_tcp.tolist(),
            "T_tracker_camera": g.T_tracker_camera.tolist(),
            "calibration_hash": g.calibration_hash,
        }
        for key, value in (("residual_mm", g.residual_mm), ("residual_deg", g.residual_deg)):
            if np.isfinite(value):
                extrinsics[key] = round(float(value), 3)
        tracker["extrinsics"] = extrinsics
        written += 1
    if not written:
        raise CalibrationRejected("no gripper has extrinsics to write")
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    return path

"""Eye-in-hand calibration: where the wrist camera sits on the gripper's tracker.

Unknowns: ``X = T_tracker_camera`` (wanted) and ``Y = T_base_board`` (where the board lay; the base
is the static reference tracker's frame, or the tracking universe). Still window ``i`` gives
``A_i = T_base_tracker`` from the tracker and ``B_i = T_camera_board`` from the camera, and
``A_i @ X @ B_i = Y`` for every ``i``. Metres and radians; poses ``(..., 4, 4)``.

OpenCV's closed forms (``cv2.calibrateHandEye``) solve rotation then translation from relative
motions; each is tried, then the best is refined by least squares on the board corners'
reprojection error (what the camera measures), and the candidate that makes the implied board
poses ``A_i X B_i`` agree best on the training windows wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from schemas.charuco import CharucoSpec
from schemas.poses import invert_T, make_T
from umi_ingest.calibration.board import BoardView
from umi_ingest.calibration.still import nearest_rotation, rotation_angle

__all__ = ["HAND_EYE_METHODS", "HandEyeFit", "fit_hand_eye", "board_errors", "mean_pose"]

HAND_EYE_METHODS = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


@dataclass(frozen=True)
class HandEyeFit:
    X: np.ndarray  # T_tracker_camera
    Y: np.ndarray  # T_base_board
    method: str  # the closed form it started from, "+refined" when refinement won
    train_rms_m: float  # board-centre disagreement over the training windows
    train_rms_rad: float


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Chordal mean of ``(N, 4, 4)`` poses: mean position, rotation nearest the mean matrix."""
    return make_T(nearest_rotation(T[:, :3, :3].mean(axis=0)), T[:, :3, 3].mean(axis=0))


def board_errors(
    A: np.ndarray, X: np.ndarray, B: np.ndarray, Y: np.ndarray, centre: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(metres, radians) per window: how far the implied board ``A X B`` lies from ``Y``.

    Position is compared at the board centre, where the camera looked: an error of ``X``'s
    rotation shows there, levered by the viewing distance, as well as in the angle.
    """
    implied = A @ X @ B
    p = implied[:, :3, :3] @ centre + implied[:, :3, 3]
    d = np.linalg.norm(p - (Y[:3, :3] @ centre + Y[:3, 3]), axis=1)
    a = rotation_angle(np.swapaxes(implied[:, :3, :3], -1, -2) @ Y[:3, :3])
    return d, a


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _closed_form(A: np.ndarray, B: np.ndarray, method: int) -> np.ndarray | None:
    try:
        R, t = cv2.calibrateHandEye(
            list(A[:, :3, :3]), list(A[:, :3, 3]), list(B[:, :3, :3]), list(B[:, :3, 3]),
            method=method,
        )  # fmt: skip
    except cv2.error:
        return None
    X = make_T(R, np.asarray(t).reshape(3))
    return X if np.isfinite(X).all() else None


def _pack(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist() + T[:3, 3].tolist() for T in (X, Y)]
    )


def _unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = make_T(Rotation.from_rotvec(x[0:3]).as_matrix(), x[3:6])
    Y = make_T(Rotation.from_rotvec(x[6:9]).as_matrix(), x[9:12])
    return X, Y


def _refine(
    A: np.ndarray,
    views: list[BoardView],
    K: np.ndarray,
    spec: CharucoSpec,
    X0: np.ndarray,
    Y0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares of the corners' reprojection through ``inv(A_i X) Y`` (px)."""
    corners = spec.corners_board()
    objs = [corners[v.ids] for v in views]
    A_inv = invert_T(A)

    def residuals(x: np.ndarray) -> np.ndarray:
        X, Y = _unpack(x)
        X_inv = invert_T(X)
        out = []
        for Ai_inv, obj, v in zip(A_inv, objs, views, strict=True):
            T = X_inv @ Ai_inv @ Y
            p = obj @ T[:3, :3].T + T[:3, 3]
            uv = p @ K.T
            out.append((uv[:, :2] / uv[:, 2:3] - v.corners_px).ravel())
        return np.concatenate(out)

    # Huber at 1 px: corner noise is well under a pixel, a misread corner well over.
    sol = least_squares(residuals, _pack(X0, Y0), loss="huber", f_scale=1.0, x_scale="jac")
    return _unpack(sol.x)


def fit_hand_eye(
    A: np.ndarray,
    views: list[BoardView],
    K: np.ndarray,
    spec: CharucoSpec,
    scale: tuple[float, float],
) -> HandEyeFit | None:
    """The best hand-eye solution for windows ``A`` (tracker poses) and ``views`` (board seen).

    ``scale`` (metres, radians) normalises the two residuals into one score (the acceptance
    limits), so that candidates are ranked by how close they come to failing either.
    """
    B = np.stack([v.T_camera_board for v in views])
    centre = spec.centre_board
    candidates: list[tuple[float, HandEyeFit]] = []

    def consider(X: np.ndarray, Y: np.ndarray | None, name: str) -> None:
        Y = mean_pose(A @ X @ B) if Y is None else Y
        d, a = board_errors(A, X, B, Y, centre)
        fit = HandEyeFit(X, Y, name, _rms(d), _rms(a))
        candidates.append((fit.train_rms_m / scale[0] + fit.train_rms_rad / scale[1], fit))

    for name, method in HAND_EYE_METHODS.items():
        X = _closed_form(A, B, method)
        if X is not None:
            consider(X, None, name)
    if not candidates:
        return None
    best = min(candidates, key=lambda c: c[0])[1]
    X, Y = _refine(A, views, K, spec, best.X, best.Y)
    consider(X, Y, best.method + "+refined")
    return min(candidates, key=lambda c: c[0])[1]

"""Sub-pixel corners of an ArUco marker from its four outer edges (see :func:`refine_corners_by_edges`).

Pixels follow OpenCV: ``(u, v)`` centred at integer coordinates; corners in ArUco's order (TL, TR,
BR, BL) as ``(4, 2)`` float arrays.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["refine_corners_by_edges", "min_side"]


def min_side(corners: np.ndarray) -> float:
    d = corners[[1, 2, 3, 0]] - corners
    return float(np.sqrt(np.einsum("ij,ij->i", d, d).min()))


def refine_corners_by_edges(
    gray: np.ndarray, corners: np.ndarray, cells: int, passes: int = 2
) -> np.ndarray:
    """(4, 2) marker corners as the intersections of its four outer edges, fitted on ``gray``.

    Why not ``cornerSubPix``: at an L-shaped corner (a dark square on a light margin) it drifts
    with blur, which scales the whole marker and so its estimated depth (0.4 mm of width on the
    simulator's 480x360 frames); an edge located by the centroid of the intensity gradient across
    it does not move with a symmetric blur. Edge points are sampled along the middle 60 % of each
    side, within 0.4 cells of the current edge (so the marker's inner bits stay out of view), and
    fitted by total least squares twice, the second time without the points far off the first
    line. A second pass, from the first's corners, runs when the first moved them by more than a
    quarter of the window (small markers, or a start found at low resolution). Returns
    ``corners`` unchanged when an edge cannot be found or the result moves too far to be a
    refinement (``cells``: marker side in cells, border included).
    """
    start = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    c, limit = start, 2.0
    for _ in range(passes):
        refined, reach = _edge_pass(gray, c, cells)
        if refined is None:
            break
        limit = max(limit, reach)
        moved = float(np.abs(refined - c).max())
        c = refined
        if moved < 0.25 * reach:  # the window was centred closely enough on the edge
            break
    if np.abs(c - start).max() > limit:
        return start
    return c


def _edge_pass(gray: np.ndarray, c: np.ndarray, cells: int) -> tuple[np.ndarray | None, float]:
    """One refinement pass: the new corners (None when an edge is not found) and the reach."""
    sides = c[[1, 2, 3, 0]] - c
    length = np.hypot(sides[:, 0], sides[:, 1])
    shortest = float(length.min())
    if shortest < 4:
        return None, 0.0
    reach = min(max(0.4 * shortest / cells, 1.0), 6.0)
    m = int(min(max(shortest / 4, 6), 24))
    along = np.linspace(0.2, 0.8, m)
    across = np.arange(-reach, reach + 1e-9, 0.5)
    normal = sides[:, ::-1] * (-1.0, 1.0) / length[:, None]
    base = (c[:, None, :] + along[:, None] * sides[:, None, :]).reshape(-1, 2)  # (4m, 2)
    normals = np.repeat(normal, m, axis=0)
    xy = (base[:, None, :] + across[:, None] * normals[:, None, :]).astype(np.float32)
    profile = cv2.remap(
        gray, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    grad = np.diff(profile.astype(np.float64), axis=1)
    grad *= np.sign(grad.sum(axis=1, keepdims=True))  # either polarity (inverted markers)
    # Dropping weak gradients keeps noise from pulling the centroid to the window's middle.
    weight = grad * (grad > 0.25 * grad.max(axis=1, keepdims=True))
    total = weight.sum(axis=1)
    ok = total > 0
    offset = (weight @ (across[1:] - 0.25)) / np.where(ok, total, 1.0)
    points = (base + offset[:, None] * normals).reshape(4, m, 2)
    ok = ok.reshape(4, m)
    if (ok.sum(axis=1) < m // 2).any():
        return None, reach
    lines = _fit_lines(points, ok)
    r = np.abs(np.einsum("sk,smk->sm", lines[:, :2], points) + lines[:, 2:])
    rms = np.sqrt((r**2 * ok).sum(axis=1, keepdims=True) / ok.sum(axis=1, keepdims=True))
    keep = ok & (r <= np.maximum(2.5 * rms, 0.3))
    if (keep.sum(axis=1) < m // 2).any():
        return None, reach
    lines = _fit_lines(points, keep)
    # Corner k is where side k - 1 meets side k: the cross product of the two lines.
    a, b = lines[[3, 0, 1, 2]], lines
    w = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    if (np.abs(w) < 1e-9).any():
        return None, reach
    out = np.stack(
        [a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]], 1
    )
    out /= w[:, None]
    if not np.isfinite(out).all():
        return None, reach
    return out, reach


def _fit_lines(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(S, 3) total-least-squares lines ``a x + b y + c = 0`` (unit normal) through masked points."""
    w = mask.astype(np.float64)
    mean = np.einsum("sm,smk->sk", w, points) / w.sum(axis=1, keepdims=True)
    d = points - mean[:, None, :]
    dx, dy = d[..., 0], d[..., 1]
    sxx, syy, sxy = (w * dx * dx).sum(1), (w * dy * dy).sum(1), (w * dx * dy).sum(1)
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of largest spread
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    return np.concatenate([normal, -(normal * mean).sum(axis=1, keepdims=True)], axis=1)

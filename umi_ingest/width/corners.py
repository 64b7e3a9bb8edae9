"""Sub-pixel corners of ArUco markers from their four outer edges (see :func:`refine_corners_by_edges`).

Pixels follow OpenCV: ``(u, v)`` centred at integer coordinates; corners in ArUco's order (TL, TR,
BR, BL) as ``(4, 2)`` float arrays. Several markers are refined in one pass of array operations
(:func:`refine_many_by_edges`): at a few dozen edge points per side, numpy's per-call cost is
most of the work, so a gripper's two finger tags cost about what one does.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["refine_corners_by_edges", "refine_many_by_edges", "refine_with_status", "min_side"]


def min_side(corners: np.ndarray) -> float:
    """The shortest side of a ``(4, 2)`` quadrilateral, pixels."""
    # Plain floats: on four points numpy's per-call costs were 5 % of measuring a frame.
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = np.asarray(corners, dtype=np.float64).tolist()
    return math.sqrt(
        min(
            (x1 - x0) ** 2 + (y1 - y0) ** 2,
            (x2 - x1) ** 2 + (y2 - y1) ** 2,
            (x3 - x2) ** 2 + (y3 - y2) ** 2,
            (x0 - x3) ** 2 + (y0 - y3) ** 2,
        )
    )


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
    return refine_many_by_edges(gray, [corners], cells, passes)[0]


def refine_many_by_edges(
    gray: np.ndarray, corners: Sequence[np.ndarray], cells: int, passes: int = 2
) -> list[np.ndarray]:
    """:func:`refine_corners_by_edges` for several markers at once (the same result for each)."""
    return list(refine_with_status(gray, corners, cells, passes)[0])


def refine_with_status(
    gray: np.ndarray,
    corners: Sequence[np.ndarray],
    cells: int,
    passes: int = 2,
    settle: float = 0.25,
) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 4, 2)`` refined corners and, per marker, whether the refinement *converged*: a pass
    found all four edges and moved the corners by less than ``settle`` of its window (a quarter
    by default: the window was centred on the edges), and the result was kept. A marker that did not converge
    may still have been moved (the last pass's result), or returned as given."""
    start = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    c = start.copy()
    limit = np.full(len(c), 2.0)
    active = np.ones(len(c), dtype=bool)
    converged = np.zeros(len(c), dtype=bool)
    for _ in range(passes):
        idx = np.flatnonzero(active)
        if not idx.size:
            break
        refined, reach, ok = _edge_pass(gray, c[idx], cells)
        active[idx[~ok]] = False  # no edge found: keep the previous pass's corners
        idx, refined, reach = idx[ok], refined[ok], reach[ok]
        limit[idx] = np.maximum(limit[idx], reach)
        moved = np.abs(refined - c[idx]).max(axis=(1, 2))
        c[idx] = refined
        done = idx[moved < settle * reach]  # the window was centred closely enough
        active[done] = False
        converged[done] = True
    too_far = np.abs(c - start).max(axis=(1, 2)) > limit
    c[too_far] = start[too_far]
    return c, converged & ~too_far


def _edge_pass(
    gray: np.ndarray, c: np.ndarray, cells: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One refinement pass over ``(T, 4, 2)`` corners: new corners, reach and success, per marker.

    Markers are grouped by their sampling grid (points per side, samples across the edge) so
    each group is one remap and one set of array operations; finger tags share one grid.
    """
    sides = c[:, [1, 2, 3, 0]] - c
    length = np.hypot(sides[..., 0], sides[..., 1])  # (T, 4)
    shortest = length.min(axis=1)
    reach = np.clip(0.4 * shortest / cells, 1.0, 6.0)
    m = np.clip(shortest / 4, 6, 24).astype(int)
    n = np.floor((2 * reach + 1e-9) / 0.5).astype(int) + 1  # len(arange(-reach, reach, 0.5))
    out = np.full_like(c, np.nan)
    ok = np.zeros(len(c), dtype=bool)
    usable = shortest >= 4
    reach = np.where(usable, reach, 0.0)
    for key in {(int(mi), int(ni)) for mi, ni in zip(m[usable], n[usable], strict=True)}:
        g = np.flatnonzero(usable & (m == key[0]) & (n == key[1]))
        out[g], ok[g] = _edge_pass_grid(gray, c[g], sides[g], length[g], reach[g], *key)
    return out, reach, ok


def _edge_pass_grid(gray, c, sides, length, reach, m: int, n: int):
    """:func:`_edge_pass` for ``G`` markers sampled on one ``m`` x ``n`` grid per side."""
    G = len(c)
    along = _along(m)
    across = -reach[:, None] + 0.5 * np.arange(n)  # (G, n)
    normal = sides[..., ::-1] * (-1.0, 1.0) / length[..., None]  # (G, 4, 2)
    base = c[:, :, None, :] + along[None, None, :, None] * sides[:, :, None, :]  # (G, 4, m, 2)
    # One contiguous float32 map per axis (OpenCV would copy strided ones).
    step = across[:, None, None, :]
    maps = [
        (base[..., k, None] + step * normal[:, :, None, None, k]).astype(np.float32).reshape(-1, n)
        for k in (0, 1)
    ]
    profile = cv2.remap(gray, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grad = np.diff(profile.astype(np.float64), axis=1)  # (G*4*m, n-1)
    grad *= np.sign(grad.sum(axis=1, keepdims=True))  # either polarity (inverted markers)
    # Dropping weak gradients keeps noise from pulling the centroid to the window's middle.
    weight = (grad * (grad > 0.25 * grad.max(axis=1, keepdims=True))).reshape(G, 4, m, n - 1)
    total = weight.sum(axis=3)
    found = total > 0
    mid = across[:, 1:] - 0.25  # centre of each difference
    offset = np.einsum("gsmk,gk->gsm", weight, mid) / np.where(found, total, 1.0)
    points = base + offset[..., None] * normal[:, :, None, :]
    ok = (found.sum(axis=2) >= m // 2).all(axis=1)
    found = found & ok[:, None, None]  # a failed marker's lines are computed, then discarded
    flat = points.reshape(G * 4, m, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        lines = _fit_lines(flat, found.reshape(G * 4, m))
        r = np.abs(np.einsum("sk,smk->sm", lines[:, :2], flat) + lines[:, 2:]).reshape(G, 4, m)
        rms = np.sqrt((r**2 * found).sum(axis=2, keepdims=True) / found.sum(axis=2, keepdims=True))
        keep = found & (r <= np.maximum(2.5 * rms, 0.3))
        ok &= (keep.sum(axis=2) >= m // 2).all(axis=1)
        lines = _fit_lines(flat, (keep & ok[:, None, None]).reshape(G * 4, m)).reshape(G, 4, 3)
        # Corner k is where side k - 1 meets side k: the cross product of the two lines.
        a, b = lines[:, [3, 0, 1, 2]], lines
        w = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        ok &= (np.abs(w) >= 1e-9).all(axis=1)
        out = (
            np.stack(
                [
                    a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                    a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                ],
                axis=-1,
            )
            / np.where(np.abs(w) >= 1e-9, w, 1.0)[..., None]
        )
    ok &= np.isfinite(out).all(axis=(1, 2))
    return out, ok


@functools.cache
def _along(m: int) -> np.ndarray:
    """Where edge points sit along a side: its middle 60 %, ``m`` of them."""
    return np.linspace(0.2, 0.8, m)


def _fit_lines(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(S, 3) total-least-squares lines ``a x + b y + c = 0`` (unit normal) through masked points."""
    w = mask.astype(np.float64)
    mean = np.einsum("sm,smk->sk", w, points) / w.sum(axis=1, keepdims=True)
    d = points - mean[:, None, :]
    cov = np.einsum("sm,smi,smj->sij", w, d, d)  # weighted scatter (S, 2, 2)
    theta = 0.5 * np.arctan2(2 * cov[:, 0, 1], cov[:, 0, 0] - cov[:, 1, 1])  # largest spread
    out = np.empty((len(points), 3))
    out[:, 0], out[:, 1] = -np.sin(theta), np.cos(theta)
    out[:, 2] = -(out[:, 0] * mean[:, 0] + out[:, 1] * mean[:, 1])
    return out

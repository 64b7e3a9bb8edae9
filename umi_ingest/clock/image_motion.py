"""Camera motion from images: rotation rate and translation over plane distance."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import av
import cv2
import numpy as np

from schemas.intrinsics import Intrinsics
from umi_ingest.clock._units import MS
from umi_ingest.clock.rate import RotationRate

# Default part of the image left out at the bottom: the fingers and their tags are rigid with the
# camera there, so their image motion says nothing about the camera's.
DEFAULT_EXCLUDE_BOTTOM = 0.4
DEFAULT_WORK_WIDTH = 320  # px: image motion is measured at about this width whatever the input


class _Lens:
    """Pixels of a (possibly downscaled) image -> normalised image coordinates, undistorted."""

    def __init__(self, intrinsics: Mapping, image_width: int):
        self.intrinsics = Intrinsics.from_json(intrinsics)
        self.scale = image_width / float(self.intrinsics.width)
        # One pixel of the downscaled image, in normalised units (RANSAC's threshold).
        self.pixel = 1.0 / (self.intrinsics.fx * self.scale)

    def normalise(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of the downscaled image -> (N, 2) normalised coordinates."""
        full = (px.astype(np.float64) + 0.5) / self.scale - 0.5  # pixel centres are integers
        return self.intrinsics.undistort_points(full, normalised=True)


class _PairTracker:
    """Features of one frame tracked into the next, and the camera motion they imply.

    Why a homography: the camera translates in front of a table 0.15-0.6 m away, so most image
    motion comes from translation, and a rotation-only fit would read it as rotation. The table is
    the dominant plane; its homography ``H = R + t n^T / d`` separates rotation from translation.
    Its decomposition leaves two solutions with points in front; both are kept and resolved later
    over the whole sequence (:func:`_resolve_plane_ambiguity`).
    """

    def __init__(self, lens: _Lens, height: int, exclude_bottom: float, n_features: int):
        self.lens = lens
        self.ylim = max(8, int(height * (1.0 - exclude_bottom)))
        self.n_features = n_features
        self.min_points = 12
        # 11 px windows over 4 pyramid levels follow ~40 px of motion between frames at 320 px;
        # larger windows or more features cost more than they add (benchmarks/clock.py).
        self.lk = {"winSize": (11, 11), "maxLevel": 3}

    def features(self, image: np.ndarray) -> np.ndarray:
        """Up to ``n_features`` Shi-Tomasi corners above the excluded band.

        Found at half resolution (a sixth of the cost, and LK refines the positions anyway).
        """
        small = cv2.resize(image[: self.ylim], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        p = cv2.goodFeaturesToTrack(small, self.n_features, 0.01, 4, blockSize=3)
        if p is None:
            return np.zeros((0, 2), np.float32)
        return (p.reshape(-1, 2) * 2.0 + 0.5).astype(np.float32)

    def candidates(self, prev: np.ndarray, cur: np.ndarray, dt_s: float):
        """(solutions, RANSAC inlier ratio) for the camera's motion prev -> cur, or None.

        A solution is (omega rad/s, unit plane normal in prev, |t| / d over the pair, R mapping
        prev to cur, t / d per second); one or two of them.
        """
        p0 = self.features(prev)
        if len(p0) < self.min_points:
            return None
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0.reshape(-1, 1, 2), None, **self.lk)
        p1 = p1.reshape(-1, 2)
        ok = (status.ravel() == 1) & (p1[:, 1] < self.ylim) & (p1[:, 1] >= 0)
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] < cur.shape[1])
        if ok.sum() < self.min_points:
            return None
        b0, b1 = self.lens.normalise(p0[ok]), self.lens.normalise(p1[ok])
        H, inliers = cv2.findHomography(
            b0, b1, cv2.RANSAC, 1.5 * self.lens.pixel, maxIters=500, confidence=0.995
        )
        if H is None or inliers is None or inliers.sum() < self.min_points:
            return None
        inl = inliers.ravel() == 1
        x0 = np.c_[b0[inl], np.ones(inl.sum())]
        n_sol, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
        out: list[Any] = []
        seen: list[int] = []
        for k in range(n_sol):
            if any(np.abs(Rs[k] - Rs[j]).max() < 1e-9 for j in seen):
                continue
            twins = [j for j in range(n_sol) if np.abs(Rs[k] - Rs[j]).max() < 1e-9]
            seen += twins
            # Of (t, n) and (-t, -n), the plane the points lie in front of.
            j = max(twins, key=lambda j: np.mean(x0 @ ns[j].ravel() > 0))
            omega = -cv2.Rodrigues(Rs[j])[0].ravel() / dt_s  # R maps prev to cur
            norm = float(np.linalg.norm(ns[j]))
            t_norm = float(np.linalg.norm(ts[j]))
            if not (norm > 0 and np.isfinite(t_norm)):  # no translation: no plane either
                norm, t_norm = 1.0, 0.0
            t_rate = ts[j].ravel() / dt_s if t_norm > 0 else np.zeros(3)
            out.append((omega, ns[j].ravel() / norm, t_norm, Rs[j], t_rate))
        return out, float(inl.mean())


def _resolve_plane_ambiguity(cands: list, new_chain: list[bool]) -> list[int]:
    """Pick one solution per pair so that the plane normal stays put (a 2-state Viterbi).

    The true plane (the table) keeps its normal from frame to frame, carried by the rotation; the
    wrong solution's normal follows the translation's direction instead. How far a normal turns
    counts in proportion to how well it is known (``|t| / d``: no translation, no normal). A
    pair that does not continue the previous one (``new_chain``) starts afresh.
    """
    n = len(cands)
    choice = [0] * n
    if n == 0:
        return choice
    states = [c if len(c) == 2 else [c[0], c[0]] for c in cands]
    # Ties (a lone pair, no translation) go to the smaller rotation.
    prior = np.array([[1e-9 * np.linalg.norm(s[0]) for s in st] for st in states])
    cost = prior[0].copy()
    back = np.zeros((n, 2), dtype=np.int64)
    for i in range(1, n):
        trans = np.zeros((2, 2))
        for a in range(2 * (not new_chain[i])):
            _, na, ta, Ra, _ = states[i - 1][a]
            predicted = Ra @ na  # the previous normal, seen from the current frame
            for b in range(2):
                _, nb, tb, _, _ = states[i][b]
                trans[a, b] = ta * tb * (1.0 - abs(float(predicted @ nb)))
        total = cost[:, None] + trans + prior[i][None, :]
        back[i] = np.argmin(total, axis=0)
        cost = total.min(axis=0)
    k = int(np.argmin(cost))
    for i in range(n - 1, -1, -1):
        choice[i] = k
        k = int(back[i, k])
    return choice


def decode_gray(
    video: str | os.PathLike, width: int = DEFAULT_WORK_WIDTH, select=None
) -> Iterator[np.ndarray | None]:
    """Grayscale frames of a video, in order, scaled to ``width`` px (aspect kept) by the decoder.

    Pass ``width=0`` for full resolution. With ``select`` (bool per frame), unselected frames are
    decoded (H.264 needs them) but not converted, and come as None. A damaged or truncated file
    ends the frames where decoding fails (the frames before it are good); one that cannot be
    opened raises ``av.FFmpegError``.
    """
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        frames = container.decode(stream)
        for i in itertools.count():
            try:
                frame = next(frames)
            except StopIteration:
                return
            except av.FFmpegError:
                return
            if select is not None and (i >= len(select) or not select[i]):
                yield None
            elif width and frame.width > width:
                h = int(round(frame.height * width / frame.width))
                yield frame.to_ndarray(format="gray", width=width, height=h, interpolation="AREA")
            else:
                yield frame.to_ndarray(format="gray")


def camera_rotation_rate(
    frames: str | os.PathLike | Iterable[np.ndarray],
    intrinsics: Mapping,
    t_ns,
    *,
    select=None,
    exclude_bottom: float = DEFAULT_EXCLUDE_BOTTOM,
    work_width: int = DEFAULT_WORK_WIDTH,
    max_pair_gap_ns: int = 100 * MS,
    n_features: int = 100,
) -> RotationRate:
    """The camera's rotation rate (and translation over plane distance) between frames.

    ``frames``: a video path, or 8-bit grayscale images in video order at any resolution with the
    intrinsics' aspect ratio (full size or already downscaled: pixels are mapped back through the
    scale). Images more than 1.2 times ``work_width`` wide are downscaled to it first. ``intrinsics`` is a
    ``session.json`` intrinsics object (full resolution). ``t_ns``: one time per frame (the
    jitter-free arrivals); ``select``: bool per frame, False frames are skipped unprocessed, which
    is how a caller measures a few high-motion windows only. A pair is two selected frames at most
    ``max_pair_gap_ns`` apart (a lost frame in between is fine). ``exclude_bottom``: the fraction
    of the image height, at the bottom, where the fingers are.

    Returns one sample per pair, at the pair's mid time, with ``translation`` and ``normal`` of
    the dominant plane filled in; ``quality`` is the RANSAC inlier ratio. Cost: about 1 ms of CPU
    per pair at 320 px (features at half resolution, pyramidal LK, homography RANSAC).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    select = np.ones(len(t_ns), dtype=bool) if select is None else np.asarray(select, dtype=bool)
    images: Iterable[np.ndarray | None] = (
        decode_gray(frames, work_width, select) if isinstance(frames, str | os.PathLike) else frames
    )
    tracker: _PairTracker | None = None
    prev, t_prev = None, 0
    mids: list[int] = []
    dts: list[int] = []
    cands: list[Any] = []
    quality: list[float] = []
    new_chain: list[bool] = []
    chained = False  # whether the previous pair ended on the frame now in ``prev``
    for i, image in enumerate(images):
        if i >= len(t_ns):
            break
        if not select[i] or image is None:
            prev = None
            continue
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.shape[1] > work_width * 1.2:
            h = int(round(image.shape[0] * work_width / image.shape[1]))
            image = cv2.resize(image, (work_width, h), interpolation=cv2.INTER_AREA)
        if tracker is None:
            lens = _Lens(intrinsics, image.shape[1])
            tracker = _PairTracker(lens, image.shape[0], exclude_bottom, n_features)
        t = int(t_ns[i])
        found = None
        if prev is not None and 0 < t - t_prev <= max_pair_gap_ns:
            found = tracker.candidates(prev, image, (t - t_prev) * 1e-9)
            if found is not None:
                cands.append(found[0])
                quality.append(found[1])
                mids.append(t_prev + (t - t_prev) // 2)
                dts.append(t - t_prev)
                new_chain.append(not chained)
        chained = found is not None
        prev, t_prev = image, t
    choice = _resolve_plane_ambiguity(cands, new_chain)
    chosen = [c[k] for c, k in zip(cands, choice, strict=True)]
    return RotationRate(
        t_ns=np.asarray(mids, dtype=np.int64),
        omega=np.array([c[0] for c in chosen]).reshape(-1, 3),
        dt_ns=np.asarray(dts, dtype=np.int64),
        quality=np.asarray(quality, dtype=np.float64),
        translation=np.array([c[4] for c in chosen]).reshape(-1, 3),
        normal=np.array([c[1] for c in chosen]).reshape(-1, 3),
    )

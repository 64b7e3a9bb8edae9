"""Offset between the two: correlating camera and tracker motion, and its drift over time."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from umi_ingest.clock._units import MS, SECOND
from umi_ingest.clock.rate import RotationRate
from umi_ingest.clock.tracker_motion import PoseTrack

DEFAULT_SEARCH_MS = (-200.0, 200.0)


@dataclass(frozen=True, eq=False)
class OffsetEstimate:
    """The camera-to-tracker offset found by correlating camera motion, and how sure it is.

    ``confidence`` in [0, 1] is the product of three factors, each 1 when good: the peak
    correlation (``peak_correlation``, of the unsmoothed series, noise included: 0 at <= 0.3, 1 at
    >= 0.9), the peak's uniqueness (``second_peak_ratio``, the best smoothed correlation outside
    the main lobe over the peak's: 1 at <= 0.5, 0 at 1), and the precision (``stderr_ns`` from a
    block jackknife: 1 at 0, 0.5 at 2 ms). Without enough motion or samples it is 0 and
    ``method`` says why; a peak at the edge of ``search_ms`` also gets 0. ``gain`` is the camera's
    rotation rate over the tracker's, ``translation_gain`` the same for translation over plane
    distance (NaN when not used), both on the smoothed series: about 1 when intrinsics,
    extrinsics and the plane are right.
    """

    offset_ns: int
    confidence: float
    method: str  # "xcorr_rotation", "xcorr_rotation_translation", or why there is no estimate
    n_samples: int
    peak_correlation: float
    second_peak_ratio: float
    stderr_ns: float
    gain: float
    motion_rms: float  # of the smoothed tracker signal, 1/s (rad/s for rotation)
    search_ms: tuple[float, float]
    translation_gain: float = float("nan")
    lags_ms: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    correlation: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def offset_ms(self) -> float:
        return self.offset_ns / MS

    def to_dict(self) -> dict:
        return {
            "offset_ns": self.offset_ns,
            "offset_ms": self.offset_ms,
            "confidence": self.confidence,
            "method": self.method,
            "n_samples": self.n_samples,
            "peak_correlation": self.peak_correlation,
            "second_peak_ratio": self.second_peak_ratio,
            "stderr_ms": self.stderr_ns / MS,
            "gain": self.gain,
            "translation_gain": self.translation_gain,
            "motion_rms": self.motion_rms,
            "search_ms": list(self.search_ms),
        }


class _Integral:
    """The tracker rate's running integral on its grid, to average it over any interval fast."""

    def __init__(self, t_ns: np.ndarray, omega: np.ndarray):
        t_ns = np.asarray(t_ns, dtype=np.int64)
        step = int(np.median(np.diff(t_ns))) if len(t_ns) > 1 else MS
        if len(t_ns) > 1 and np.abs(np.diff(t_ns) - step).max() > step // 100:
            grid = np.arange(t_ns[0], t_ns[-1] + 1, step, dtype=np.int64)
            omega = np.stack([np.interp(grid, t_ns, omega[:, k]) for k in range(3)], axis=1)
            t_ns = grid
        bad = ~np.isfinite(omega).all(axis=1)
        w = np.where(bad[:, None], 0.0, omega) * (step * 1e-9)
        self.t0 = int(t_ns[0]) - step // 2  # node k is at t0 + k * step
        self.step = step
        self.W = np.vstack([np.zeros((1, 3)), np.cumsum(w, axis=0)])
        self.bad = np.r_[0, np.cumsum(bad)]
        self.n = len(t_ns)

    def _at(self, x: np.ndarray) -> np.ndarray:
        """W at fractional node positions ``x`` in [0, n], linearly interpolated."""
        i = np.minimum(x.astype(np.int64), self.n - 1)
        lo, hi = np.take(self.W, i, axis=0), np.take(self.W, i + 1, axis=0)  # take: fast gather
        return lo + (hi - lo) * (x - i)[:, None]

    def mean_rate(self, a_ns: np.ndarray, b_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean rate over each [a, b] (M, 3), valid (M,)): inside the grid, no gap touched."""
        u = (a_ns - self.t0) / self.step
        v = (b_ns - self.t0) / self.step
        valid = (u >= 0) & (v <= self.n)
        iu = np.clip(np.floor(u).astype(np.int64), 0, self.n)
        iv = np.clip(np.ceil(v).astype(np.int64), 0, self.n)
        valid &= self.bad[iv] == self.bad[iu]
        out = self._at(np.clip(v, 0, self.n)) - self._at(np.clip(u, 0, self.n))
        span = np.maximum(b_ns - a_ns, 1) * 1e-9
        return out / span[:, None], valid


@dataclass(frozen=True)
class _Plane:
    """The dominant plane (the table) in the tracking universe: ``normal . x = c``, metres."""

    normal: np.ndarray
    c: float


def _fit_plane(a, b, translation, normal, poses: PoseTrack, lag_ns: float) -> _Plane | None:
    """The plane the image homographies saw, in the universe, with the tracker poses at a lag.

    The normal is the image normals carried into the universe by the tracker's orientation
    (robust mean); its offset ``c`` makes the tracker's translation over the plane distance match
    the image's (median ratio). Only pairs with clear translation count: without it the
    homography says nothing about the plane. None when the normals disagree (no dominant static
    plane), and then the estimate uses rotation alone.
    """
    pa, va = poses.position(a - lag_ns)
    pb, vb = poses.position(b - lag_ns)
    speed = np.linalg.norm(translation, axis=1)
    moving = va & vb & np.isfinite(normal).all(axis=1) & np.isfinite(speed)
    if moving.sum() < 20:
        return None
    moving &= speed > max(0.1, float(np.median(speed[moving])))
    if moving.sum() < 20:
        return None
    n_u = poses.to_universe(a[moving] - lag_ns, normal[moving])
    mean = np.median(n_u, axis=0)
    inlier = np.ones(len(n_u), dtype=bool)
    for _ in range(3):
        mean = mean / max(np.linalg.norm(mean), 1e-12)
        inlier = n_u @ mean > np.cos(np.deg2rad(15.0))
        if inlier.sum() < 10:
            return None
        mean = n_u[inlier].mean(axis=0)
    if inlier.mean() < 0.5:
        return None
    mean = mean / np.linalg.norm(mean)
    dt = (b - a)[moving][inlier] * 1e-9
    moved = np.linalg.norm((pb - pa)[moving][inlier], axis=1)
    distance = moved / (speed[moving][inlier] * dt)  # how far the plane must be for that flow
    c = float(np.median(distance + pa[moving][inlier] @ mean))
    return _Plane(mean, c)


class _Scorer:
    """Weighted correlation of camera samples with the tracker over the same intervals.

    Features: the rotation rate (3, rad/s) and optionally the translation over plane distance
    (3, 1/s), all in the camera frame. Both series are smoothed by the same Gaussian over the
    camera samples' times before they are correlated: hand motion lives below a few hertz while
    both series carry noise up to the frame rate, and that noise, not the motion, would otherwise
    decide where a broad peak tops out. One linear operator applied to both cannot shift the peak.
    """

    def __init__(self, cam_t, cam_dt, features, tracker_at, lags_ns, smooth_ns: float):
        self.a, self.b = cam_t - cam_dt / 2.0, cam_t + cam_dt / 2.0
        self.tracker_at = tracker_at  # (a, b) -> (features (N, k), valid (N,))
        # Only samples usable at every candidate lag, so that each lag sees the same data.
        valid = np.isfinite(features).all(axis=1)
        for lag in (lags_ns.min(), lags_ns.max(), np.median(lags_ns)):
            valid &= tracker_at(self.a - lag, self.b - lag)[1]
        self.keep = valid
        self.c = np.where(valid[:, None], np.nan_to_num(features), 0.0)
        self.w = valid.astype(np.float64)
        n = len(cam_t)
        if smooth_ns > 0 and n:
            lo = np.searchsorted(cam_t, cam_t - 3 * smooth_ns, side="left")
            hi = np.searchsorted(cam_t, cam_t + 3 * smooth_ns, side="right")
        else:
            lo, hi = np.arange(n), np.arange(n) + 1
        rows = np.repeat(np.arange(n), hi - lo)
        spans = [np.arange(a, b) for a, b in zip(lo, hi, strict=True)]
        cols = np.concatenate(spans or [np.zeros(0)])
        cols = cols.astype(np.int64)
        d = (cam_t[cols] - cam_t[rows]) / smooth_ns if smooth_ns > 0 else np.zeros(len(rows))
        self.kernel = sparse.csr_matrix((np.exp(-0.5 * d * d), (rows, cols)), shape=(n, n))
        self._cached: tuple[np.ndarray, sparse.csr_matrix, np.ndarray] | None = None

    def tracker(self, lag_ns: float) -> np.ndarray:
        f, valid = self.tracker_at(self.a - lag_ns, self.b - lag_ns)
        return np.where(valid[:, None], np.nan_to_num(f), 0.0)

    def _operator(self, w: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
        """The smoothing for weights ``w`` (row-normalised kernel times w), cached per ``w``."""
        if self._cached is None or self._cached[0] is not w:
            S = self.kernel @ sparse.diags(w)
            norm = np.asarray(S.sum(axis=1)).ravel()
            S = sparse.diags(1.0 / np.maximum(norm, 1e-12)) @ S
            self._cached = (w, S.tocsr(), S @ self.c)
        return self._cached[1], self._cached[2]

    def smoothed(self, lag_ns: float, w: np.ndarray | None = None):
        """(camera, tracker) smoothed series at a lag, (N, k) each."""
        S, camera = self._operator(self.w if w is None else w)
        return camera, S @ self.tracker(lag_ns)

    def score(self, lag_ns: float, w: np.ndarray | None = None, raw: bool = False) -> float:
        """The correlation at a lag; ``raw``: of the unsmoothed series (noise included)."""
        w = self.w if w is None else w
        sw = w.sum()
        if sw <= 0:
            return 0.0
        c, B = (self.c, self.tracker(lag_ns)) if raw else self.smoothed(lag_ns, w)
        c = c - (w @ c) / sw
        B = B - (w @ B) / sw
        num = float(np.sum(w[:, None] * c * B))
        den = float(np.sqrt(np.sum(w[:, None] * c * c) * np.sum(w[:, None] * B * B)))
        return num / den if den > 0 else 0.0

    def curve(self, lags_ns: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        """:meth:`score` at every lag: the tracker evaluated at all of them in one call, and the
        smoothing one sparse product for all (the search scores a few hundred lags per camera,
        which one at a time cost more than the image motion of the frames)."""
        lags_ns = np.asarray(lags_ns, dtype=np.float64)
        w = self.w if w is None else w
        sw = w.sum()
        if sw <= 0 or not len(lags_ns):
            return np.zeros(len(lags_ns))
        S, camera = self._operator(w)
        c = camera - (w @ camera) / sw
        cc = float(np.sum(w[:, None] * c * c))
        n = len(self.a)
        out = []
        for part in np.array_split(lags_ns, max(1, len(lags_ns) // 64)):
            f, valid = self.tracker_at(
                (self.a[None, :] - part[:, None]).ravel(), (self.b[None, :] - part[:, None]).ravel()
            )
            B = np.where(valid[:, None], np.nan_to_num(f), 0.0).reshape(len(part), n, -1)
            k = B.shape[2]
            B = (S @ B.transpose(1, 0, 2).reshape(n, -1)).reshape(n, len(part), k)
            B = B - np.einsum("n,nlk->lk", w, B)[None] / sw
            num = np.einsum("n,nk,nlk->l", w, c, B)
            bb = np.einsum("n,nlk,nlk->l", w, B, B)
            den = np.sqrt(cc * bb)
            out.append(np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0))
        return np.concatenate(out)

    def motion_rms(self, lag_ns: float) -> float:
        """RMS of the smoothed tracker features over the usable samples."""
        if not self.keep.any():
            return 0.0
        B = self.smoothed(lag_ns)[1][self.keep]
        return float(np.sqrt(np.mean(np.sum(B * B, axis=1))))

    def gains(self, lag_ns: float, smoothed: bool = False) -> np.ndarray:
        """Camera over tracker, least squares, per group of three features.

        Raw series give the fit residuals; smoothed ones a gain less shrunk by tracker noise.
        """
        if smoothed:
            c, B = (x[self.keep] for x in self.smoothed(lag_ns))
        else:
            B = self.tracker(lag_ns)[self.keep]
            c = self.c[self.keep]
        k = c.shape[1] // 3
        return np.array(
            [
                np.sum(c[:, 3 * g : 3 * g + 3] * B[:, 3 * g : 3 * g + 3])
                / max(np.sum(B[:, 3 * g : 3 * g + 3] ** 2), 1e-12)
                for g in range(k)
            ]
        )

    def robust_weights(self, lag_ns: float) -> np.ndarray:
        """Tukey weights of the residuals of ``camera ~ gain * tracker`` at a lag.

        Raw (unsmoothed) residuals: a wrong image measurement is one sample, not a trend.
        """
        keep = self.keep
        B = self.tracker(lag_ns)[keep]
        c = self.c[keep]
        r = np.linalg.norm(c - np.repeat(self.gains(lag_ns), 3) * B, axis=1)
        # Idle stretches fit exactly; a scale from them alone would reject all motion.
        scale = max(1.4826 * float(np.median(r)), 0.1 * float(np.sqrt(np.mean(c * c))), 1e-9)
        u = r / (4.685 * scale)
        w = np.zeros(len(self.c))
        w[keep] = np.where(u < 1, (1 - u**2) ** 2, 0.0)
        return w


def _peak(lags: np.ndarray, curve: np.ndarray) -> tuple[int, float]:
    """(index of the maximum, sub-step position by a parabola through it and its neighbours)."""
    i = int(np.argmax(curve))
    if 0 < i < len(curve) - 1:
        y0, y1, y2 = curve[i - 1], curve[i], curve[i + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        return i, float(lags[i] + np.clip(frac, -0.5, 0.5) * (lags[1] - lags[0]))
    return i, float(lags[i])


def _second_peak_ratio(curve: np.ndarray, i: int) -> float:
    """Best correlation outside the main lobe (down to half the peak) over the peak's."""
    peak = curve[i]
    if peak <= 0:
        return 1.0
    lo, hi = i, i
    while lo > 0 and curve[lo - 1] > 0.5 * peak:
        lo -= 1
    while hi < len(curve) - 1 and curve[hi + 1] > 0.5 * peak:
        hi += 1
    outside = np.r_[curve[:lo], curve[hi + 1 :]]
    return float(max(outside.max(), 0.0) / peak) if len(outside) else 0.0


def _confidence(peak: float, ratio: float, stderr_ns: float) -> float:
    f_peak = np.clip((peak - 0.3) / 0.6, 0.0, 1.0)
    f_unique = np.clip((1.0 - ratio) / 0.5, 0.0, 1.0)
    f_precise = 1.0 / (1.0 + (stderr_ns / (2 * MS)) ** 2)
    return float(f_peak * f_unique * f_precise)


@dataclass
class _Search:
    index: int  # on the coarse grid
    lag_ns: float
    weights: np.ndarray
    coarse: np.ndarray


def _search(scorer: _Scorer, lags: np.ndarray, start_ns: float | None = None) -> _Search:
    """The peak: coarse, robust reweighting there (at ``start_ns`` if given, skipping the first
    coarse pass), coarse again, then a 0.25 ms grid around the top with a parabola through it."""
    if start_ns is None:
        _, start_ns = _peak(lags, scorer.curve(lags))
    w = scorer.robust_weights(start_ns)
    coarse = scorer.curve(lags, w)
    i, _ = _peak(lags, coarse)
    step = lags[1] - lags[0] if len(lags) > 1 else MS
    fine = lags[i] + np.arange(-step, step + 1, 0.25 * MS)
    _, lag = _peak(fine, scorer.curve(fine, w))
    return _Search(i, lag, scorer.robust_weights(lag), coarse)


def estimate_offset(
    cam_t_ns,
    cam_omega,
    trk_t_ns,
    trk_omega,
    search_ms: tuple[float, float] = DEFAULT_SEARCH_MS,
    *,
    cam_dt_ns=None,
    cam_translation=None,
    cam_normal=None,
    trk_poses: PoseTrack | None = None,
    step_ms: float = 2.0,
    smooth_ms: float = 50.0,
    min_samples: int = 60,
    min_motion: float = 0.02,
) -> OffsetEstimate:
    """The offset (``camera time - tracker time`` of the same motion) within ``search_ms``.

    ``cam_*``: camera samples, each the mean over ``cam_dt_ns`` around its time (default: the
    median spacing); ``trk_*``: the tracker's rotation rate on a uniform grid (resampled if not),
    NaN in gaps; all in the camera frame, rad/s. For each candidate lag the tracker rate is
    averaged over each camera interval shifted by the lag, and the two are correlated (all
    components, means removed, smoothed alike). The best lag on a ``step_ms`` grid is refined on
    a 0.25 ms grid around it with a parabola through the top; before that, camera samples that
    disagree with the tracker at a first peak are down-weighted (Tukey), so that a few wrong image
    measurements cannot move it.

    With ``cam_translation`` and ``cam_normal`` (from :func:`camera_rotation_rate`) and the
    tracker's ``trk_poses``, the translation channel joins in: the image's translation over the
    plane distance against the tracker's translation over the distance to the same plane, which
    is fitted in the tracking universe (:func:`_fit_plane`), then refitted once at the estimate.
    Translation moves the image far more than a hand's rotation does, so this is where most of
    the timing information is when the scene is a table. Without a consistent plane the
    estimate falls back to rotation alone (``method`` says which).
    """
    cam_t = np.asarray(cam_t_ns, dtype=np.int64)
    cam_omega = np.asarray(cam_omega, dtype=np.float64).reshape(-1, 3)
    lo_ms, hi_ms = float(search_ms[0]), float(search_ms[1])
    lags = np.arange(lo_ms, hi_ms + 0.5 * step_ms, step_ms) * MS

    def none(method: str, n: int = 0, motion: float = 0.0) -> OffsetEstimate:
        return OffsetEstimate(
            0, 0.0, method, n, 0.0, 1.0, float("inf"), 0.0, motion, (lo_ms, hi_ms)
        )

    if len(cam_t) < 2 or len(trk_t_ns) < 2:
        return none("no_samples", len(cam_t))
    if cam_dt_ns is None:
        cam_dt = np.full(len(cam_t), float(np.median(np.diff(np.sort(cam_t)).astype(np.float64))))
    else:
        cam_dt = np.asarray(cam_dt_ns, dtype=np.float64)
    order = np.argsort(cam_t, kind="stable")
    t, dt, omega = cam_t[order].astype(np.float64), cam_dt[order], cam_omega[order]
    integral = _Integral(np.asarray(trk_t_ns), np.asarray(trk_omega, dtype=np.float64))
    smooth_ns = smooth_ms * MS
    scorer: _Scorer | None = None
    found: _Search | None = None
    method = "xcorr_rotation_translation"
    if cam_translation is not None and cam_normal is not None and trk_poses is not None:
        trans = np.asarray(cam_translation, dtype=np.float64).reshape(-1, 3)[order]
        normal = np.asarray(cam_normal, dtype=np.float64).reshape(-1, 3)[order]
        features = np.hstack([omega, trans])
        a, b = t - dt / 2.0, t + dt / 2.0
        # The plane hardly depends on the lag (it is static; the lag only blurs the distance
        # scale), so the first fit is at the middle of the range and the second at the estimate.
        lag0 = 0.5 * (lags[0] + lags[-1])
        for _attempt in range(2):
            plane = _fit_plane(
                a, b, trans, normal, trk_poses, lag0 if found is None else found.lag_ns
            )
            if plane is None:
                break
            joint_at = _joint_features(integral, trk_poses, plane)
            joint = _Scorer(t, dt, features, joint_at, lags, smooth_ns)
            if joint.keep.sum() < min_samples:
                break
            # The second attempt starts at the first one's estimate.
            scorer, found = joint, _search(joint, lags, None if found is None else found.lag_ns)
    if scorer is None:
        scorer, method = (
            _Scorer(t, dt, omega, integral.mean_rate, lags, smooth_ns),
            "xcorr_rotation",
        )
        if scorer.keep.sum() < min_samples:
            return none("too_few_samples", int(scorer.keep.sum()), scorer.motion_rms(0.0))
        found = _search(scorer, lags)

    assert found is not None  # set with scorer
    n = int(scorer.keep.sum())
    motion = scorer.motion_rms(found.lag_ns)
    if motion < min_motion:
        return none("insufficient_motion", n, motion)
    lag, w = found.lag_ns, found.weights
    peak = float(scorer.score(lag, w, raw=True))
    ratio = _second_peak_ratio(found.coarse, found.index)
    stderr = _jackknife_stderr(scorer, w, lag)
    confidence = _confidence(peak, ratio, stderr)
    if found.index in (0, len(lags) - 1):
        method, confidence = "peak_at_search_limit", 0.0
    gains = scorer.gains(lag, smoothed=True)
    return OffsetEstimate(
        offset_ns=int(round(lag)),
        confidence=confidence,
        method=method,
        n_samples=n,
        peak_correlation=peak,
        second_peak_ratio=ratio,
        stderr_ns=stderr,
        gain=float(gains[0]),
        motion_rms=motion,
        search_ms=(lo_ms, hi_ms),
        translation_gain=float(gains[1]) if len(gains) > 1 else float("nan"),
        lags_ms=lags / MS,
        correlation=found.coarse,
    )


def _joint_features(integral: _Integral, poses: PoseTrack, plane: _Plane):
    """(a, b) -> ([rotation rate, translation over plane distance] (N, 6), valid (N,))."""

    def at(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rate, ok = integral.mean_rate(a, b)
        pa, va = poses.position(a)
        pb, vb = poses.position(b)
        distance = plane.c - pa @ plane.normal
        # As the homography's t: the earlier camera centre seen from the later camera.
        moved = poses.to_camera(b, pa - pb)
        trans = moved / (np.maximum(distance, 1e-3) * np.maximum(b - a, 1) * 1e-9)[:, None]
        return np.hstack([rate, trans]), ok & va & vb & (distance > 0.02)

    return at


def _jackknife_stderr(scorer: _Scorer, w: np.ndarray, lag: float, blocks: int = 8) -> float:
    """Standard error of the peak lag, leaving out one of ``blocks`` stretches of time at a time."""
    idx = np.flatnonzero(w > 0)
    if len(idx) < 2 * blocks:
        return float("inf")
    fine = np.arange(-3.0, 3.01, 0.25) * MS + lag
    estimates = []
    for part in np.array_split(idx, blocks):
        wk = w.copy()
        wk[part] = 0.0
        estimates.append(_peak(fine, scorer.curve(fine, wk))[1])
    est = np.asarray(estimates)
    return float(np.sqrt((blocks - 1) / blocks * np.sum((est - est.mean()) ** 2)))


@dataclass(frozen=True, eq=False)
class DriftEstimate:
    """How the offset changes over the session, from offsets estimated in windows.

    ``drift_ppm``: the fitted slope of offset against host time, ppm (ns per ms); ``significant``
    when at least three windows were confident and the slope exceeds three standard errors.
    """

    drift_ppm: float
    stderr_ppm: float
    significant: bool
    t_ref_ns: int  # the line passes through the session's offset here
    window_t_ns: np.ndarray
    window_offset_ns: np.ndarray
    window_confidence: np.ndarray

    def to_dict(self) -> dict:
        return {
            "drift_ppm": self.drift_ppm,
            "stderr_ppm": self.stderr_ppm,
            "significant": self.significant,
            "n_windows": int(len(self.window_t_ns)),
            "window_offset_ms": [float(v) / MS for v in self.window_offset_ns],
            "window_confidence": [float(v) for v in self.window_confidence],
        }


def estimate_drift(
    cam: RotationRate,
    trk: RotationRate,
    offset: OffsetEstimate,
    *,
    trk_poses: PoseTrack | None = None,
    window_s: float = 60.0,
    search_half_ms: float = 20.0,
    min_confidence: float = 0.3,
) -> DriftEstimate:
    """Offsets in windows of ``window_s`` (searched near the session's), and a line through them."""
    empty = np.zeros(0)
    t_ref = int(np.median(cam.t_ns)) if len(cam) else 0
    if len(cam) == 0:
        return DriftEstimate(0.0, float("inf"), False, t_ref, empty, empty, empty)
    center = offset.offset_ns / MS
    search = (center - search_half_ms, center + search_half_ms)
    t0, t1 = int(cam.t_ns.min()), int(cam.t_ns.max())
    n_windows = int(round((t1 - t0) / (window_s * SECOND)))
    if n_windows < 3:  # two points always fit a line
        return DriftEstimate(0.0, float("inf"), False, t_ref, empty, empty, empty)
    edges = np.linspace(t0, t1 + 1, n_windows + 1)
    t_list: list[int] = []
    off_list: list[float] = []
    conf_list: list[float] = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (cam.t_ns >= a) & (cam.t_ns < b)
        est = estimate_offset(
            cam.t_ns[m],
            cam.omega[m],
            trk.t_ns,
            trk.omega,
            search,
            cam_dt_ns=cam.dt_ns[m],
            cam_translation=None if cam.translation is None else cam.translation[m],
            cam_normal=None if cam.normal is None else cam.normal[m],
            trk_poses=trk_poses,
        )
        t_list.append(int(np.median(cam.t_ns[m])) if m.any() else int((a + b) / 2))
        off_list.append(est.offset_ns)
        conf_list.append(est.confidence)
    ts, offs, confs = np.array(t_list), np.array(off_list, dtype=np.float64), np.array(conf_list)
    good = confs >= min_confidence
    if good.sum() < 3:
        return DriftEstimate(0.0, float("inf"), False, t_ref, ts, offs, confs)
    x = (ts[good] - t_ref) * 1e-9
    y = offs[good] * 1e-9
    slope, intercept = np.polyfit(x, y, 1, w=confs[good])
    resid = y - (intercept + slope * x)
    dof = max(int(good.sum()) - 2, 1)
    se = np.sqrt(np.sum(resid**2) / dof / max(np.sum((x - x.mean()) ** 2), 1e-12))
    drift, se_ppm = float(slope * 1e6), float(se * 1e6)
    return DriftEstimate(drift, se_ppm, bool(abs(drift) > 3 * se_ppm), t_ref, ts, offs, confs)

"""Device clock -> host clock: the jitter-free arrival of a camera's frames on the host."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.raw_logs import CameraTimestamps
from umi_ingest.clock._units import MS


@dataclass(frozen=True)
class ClockMap:
    """The affine map from a camera's device clock to the host clock, jitter removed.

    ``host = host_ref_ns + (device - device_ref_ns) / (1 + drift_ppm * 1e-6)``. The jitter figures
    are how late the fitted frames arrived above the envelope, in ns.
    """

    device_ref_ns: int
    host_ref_ns: int
    drift_ppm: float
    n_frames: int  # rows fitted
    n_outliers: int  # rows left out: impossibly early arrivals (a host clock step, a bad stamp)
    jitter_median_ns: float
    jitter_p99_ns: float

    def t_arrival_host_ns(self, device_time_ns) -> np.ndarray:
        """Jitter-free arrival times on the host clock of frames with these device times."""
        d = (np.asarray(device_time_ns, dtype=np.int64) - self.device_ref_ns).astype(np.float64)
        return self.host_ref_ns + np.round(d / (1.0 + self.drift_ppm * 1e-6)).astype(np.int64)

    def to_dict(self) -> dict:
        return {
            "drift_ppm": self.drift_ppm,
            "device_ref_ns": self.device_ref_ns,
            "host_ref_ns": self.host_ref_ns,
            "n_frames": self.n_frames,
            "n_outliers": self.n_outliers,
            "jitter_median_ms": self.jitter_median_ns / MS,
            "jitter_p99_ms": self.jitter_p99_ns / MS,
        }


def device_to_host(timestamps: CameraTimestamps) -> ClockMap:
    """Fit host arrival time against device time with a line under every arrival.

    Transfer jitter only delays arrivals, so the jitter-free arrival is the *lower envelope* of
    ``host(device)``, not a mean fit. Of the lines below all points, the one closest to them on
    average (the linear programme of clock synchronisation, Moon et al. 1999) is the lower convex
    hull's edge above the points' mean device time: precise to a fraction of the jitter's own
    floor, so drift to well under a ppm over a minute. Arrivals far below a robust preliminary
    envelope (earlier than any transfer allows) are left out first, so one bad stamp cannot tilt
    the line. Raises ``ValueError`` without rows.
    """
    device = np.asarray(timestamps.device_time_ns, dtype=np.int64)
    host = np.asarray(timestamps.host_time_ns, dtype=np.int64)
    if len(device) == 0:
        raise ValueError(f"{timestamps.file}: no timestamp rows to fit a device-to-host clock")
    d_ref, h_ref = int(device.min()), int(host[np.argmin(device)])
    # Seconds since the reference, minus the unit slope: y is what the jitter and drift add.
    x = (device - d_ref).astype(np.float64) * 1e-9
    y = (host - h_ref).astype(np.float64) * 1e-9 - x
    if len(x) < 2 or np.ptp(x) <= 0:
        a, b = float(np.min(y)), 0.0
        keep = np.ones(len(x), dtype=bool)
    else:
        keep = _not_impossibly_early(x, y)
        a, b = _lower_hull_line(x[keep], y[keep])
    late = y[keep] - (a + b * x[keep])
    return ClockMap(
        device_ref_ns=d_ref,
        host_ref_ns=h_ref + int(round(a * 1e9)),
        # host = h_ref + a + x (1 + b)  =>  d device / d host = 1 / (1 + b)
        drift_ppm=float((1.0 / (1.0 + b) - 1.0) * 1e6),
        n_frames=int(keep.sum()),
        n_outliers=int((~keep).sum()),
        jitter_median_ns=float(np.median(late) * 1e9),
        jitter_p99_ns=float(np.percentile(late, 99) * 1e9),
    )


def _not_impossibly_early(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Rows not far below a trimmed-regression envelope (refit on the lowest quarter)."""
    keep = np.ones(len(x), dtype=bool)
    for _ in range(5):
        b, a = np.polyfit(x[keep], y[keep], 1)
        r = y - (a + b * x)
        keep = r <= np.quantile(r, 0.25)
        if keep.sum() < 2:
            keep = np.ones(len(x), dtype=bool)
            break
    floor, quarter = np.quantile(r, [0.02, 0.25])
    return r >= floor - max(3.0 * (quarter - floor), 0.5e-3)


def _lower_hull_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of the lower convex hull's edge above mean(x) (Andrew's monotone chain)."""
    order = np.lexsort((y, x))
    xs, ys = x[order], y[order]
    hull: list[int] = []
    for i in range(len(xs)):
        while len(hull) >= 2:
            j, k = hull[-2], hull[-1]
            # Pop k while it is not strictly below the chord j -> i.
            if (xs[k] - xs[j]) * (ys[i] - ys[j]) - (ys[k] - ys[j]) * (xs[i] - xs[j]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    hx, hy = xs[hull], ys[hull]
    if len(hull) < 2 or hx[-1] <= hx[0]:
        return float(np.min(y)), 0.0
    k = int(np.clip(np.searchsorted(hx, np.mean(x), side="right") - 1, 0, len(hull) - 2))
    b = (hy[k + 1] - hy[k]) / (hx[k + 1] - hx[k])
    return float(hy[k] - b * hx[k]), float(b)

"""Feature statistics in LeRobot's layout (``lerobot/datasets/compute_stats.py``, v3.0).

Every statistic is a list: ``min``, ``max``, ``mean``, ``std``, ``count`` (``[n]``) and the
quantiles ``q01``, ``q10``, ``q50``, ``q90``, ``q99``.

- Vectors (n, d): per dimension over the frames, shape (d,). Quantiles are exact here
  (``numpy.quantile``, linear), where LeRobot estimates them from a 5000-bin histogram; the
  dataset's statistics are computed over all its frames, not merged from episodes.
- Images: as LeRobot does, per channel over a sample of each episode's frames (its
  ``sample_indices``: all frames up to 100, then ``n ** 0.75`` of them, evenly spaced), each
  downsampled by LeRobot's ``auto_downsample_height_width`` (stride ``int(long_side / 150)`` when
  the long side is 300 px or more), scaled to [0, 1], shape (3, 1, 1); ``count`` is the number of
  images sampled. Pixel values are 8-bit, so a 256-bin histogram per channel holds them exactly:
  the dataset's image statistics come from the summed histograms of every sampled image.
"""

from __future__ import annotations

import numpy as np

__all__ = ["QUANTILES", "vector_stats", "sample_indices", "downsample", "ImageStats", "to_json"]

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_QKEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of (n, d) values (or (n,), treated as (n, 1))."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for key, q in zip(_QKEYS, np.quantile(x, QUANTILES, axis=0), strict=True):
        out[key] = q
    return out


def sample_indices(n: int) -> list[int]:
    """LeRobot's frame sample for image statistics (``estimate_num_samples``, power 0.75)."""
    lo = min(100, n)
    count = max(lo, min(int(n**0.75), 10_000))
    return sorted(set(np.round(np.linspace(0, n - 1, count)).astype(int).tolist()))


def downsample(rgb: np.ndarray) -> np.ndarray:
    """LeRobot's ``auto_downsample_height_width`` on an (H, W, 3) image."""
    h, w = rgb.shape[:2]
    if max(h, w) < 300:
        return rgb
    f = int(w / 150) if w > h else int(h / 150)
    return rgb[::f, ::f]


class ImageStats:
    """Per-channel 8-bit histograms of sampled images; :meth:`stats` in LeRobot's layout."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.images = 0

    def add(self, rgb: np.ndarray) -> None:
        small = downsample(rgb)
        for c in range(3):
            self.hist[c] += np.bincount(small[..., c].ravel(), minlength=256)
        self.images += 1

    def merge(self, other: ImageStats) -> None:
        self.hist += other.hist
        self.images += other.images

    def stats(self) -> dict[str, np.ndarray]:
        values = np.arange(256, dtype=np.float64) / 255.0
        out: dict[str, list[float]] = {k: [] for k in ("min", "max", "mean", "std", *_QKEYS)}
        for h in self.hist:
            total = h.sum()
            seen = np.nonzero(h)[0]
            mean = float((h * values).sum() / total)
            out["min"].append(float(values[seen[0]]))
            out["max"].append(float(values[seen[-1]]))
            out["mean"].append(mean)
            out["std"].append(float(np.sqrt((h * (values - mean) ** 2).sum() / total)))
            cum = np.cumsum(h)
            for key, q in zip(_QKEYS, QUANTILES, strict=True):
                # numpy's "linear" quantile of the expanded sample, from the histogram
                pos = q * (total - 1)
                lo_i, hi_i = int(np.floor(pos)), int(np.ceil(pos))
                lo_v = values[np.searchsorted(cum, lo_i, side="right")]
                hi_v = values[np.searchsorted(cum, hi_i, side="right")]
                out[key].append(float(lo_v + (hi_v - lo_v) * (pos - lo_i)))
        result = {k: np.array(v).reshape(3, 1, 1) for k, v in out.items()}
        result["count"] = np.array([self.images], dtype=np.int64)
        return result


def to_json(stats: dict[str, np.ndarray]) -> dict[str, list]:
    """Statistics as JSON lists (nested for images), as ``meta/stats.json`` holds them."""
    return {k: np.asarray(v).tolist() for k, v in stats.items()}

"""Angular velocity samples of the camera: what image motion and the tracker both yield."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class RotationRate:
    """Angular velocity samples of the camera (rad/s, camera frame).

    Sample ``i`` is the mean rate over ``[t_ns[i] - dt_ns[i] / 2, t_ns[i] + dt_ns[i] / 2]``. For
    unpacking, ``t, omega = rate`` yields ``(t_ns, omega)``.
    """

    t_ns: np.ndarray  # int64 (N,)
    omega: np.ndarray  # float64 (N, 3), NaN where unknown
    dt_ns: np.ndarray  # int64 (N,), the interval each sample averages over
    quality: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per sample, method's own
    # Image motion only: the dominant plane's translation per second over its distance (1/s, in
    # the later frame of the pair) and its unit normal (earlier frame), from the homography.
    translation: np.ndarray | None = None
    normal: np.ndarray | None = None

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.t_ns, self.omega))

    def __len__(self) -> int:
        return len(self.t_ns)

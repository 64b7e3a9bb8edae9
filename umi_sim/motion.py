"""Smooth hand motion: minimum-jerk segments between waypoints, sampled at any times.

A trajectory is a list of waypoints ``(t_s, T_world_tcp, width_m)``; between two waypoints position
moves along a straight line, orientation along the geodesic (slerp), and width linearly, all timed by
the minimum-jerk profile ``s(u) = 10u^3 - 15u^4 + 6u^5`` (Flash & Hogan), which is how people move a
hand-held tool from rest to rest. A slow sway of about a millimetre is added on top, because nobody
holds a gripper perfectly still.

A segment may begin before the previous one ends (``lead_s`` of :meth:`Trajectory.to`): then the
segments are superposed, each adding its own minimum-jerk displacement over its own span, which is
how co-articulated human sub-movements combine (Flash & Henis 1991, "Arm trajectory modifications
during reaching towards visual targets"). Without any lead both forms give the same path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.poses import make_T


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling on ``u`` in [0, 1] (clipped outside)."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)


@dataclass
class Trajectory:
    """Waypoints of one gripper. Times strictly increase; append with :meth:`to` and :meth:`hold`."""

    t_s: list[float] = field(default_factory=list)
    position_m: list[np.ndarray] = field(default_factory=list)
    rotation: list[Rotation] = field(default_factory=list)
    width_m: list[float] = field(default_factory=list)
    sway_seed: int = 0
    # begin_s[k]: when segment k (from waypoint k to k + 1) begins; empty while no segment leads.
    begin_s: list[float] = field(default_factory=list)

    @property
    def end_s(self) -> float:
        return self.t_s[-1]

    def start(self, t_s: float, position_m, rotation: Rotation, width_m: float) -> Trajectory:
        self.t_s, self.position_m, self.rotation, self.width_m = (
            [t_s],
            [np.asarray(position_m)],
            [rotation],
            [width_m],
        )
        return self

    def to(
        self,
        duration_s: float,
        position_m=None,
        rotation: Rotation | None = None,
        width_m: float | None = None,
        lead_s: float = 0.0,
    ) -> Trajectory:
        """Move to a new waypoint over ``duration_s``; unspecified parts stay where they are.

        With ``lead_s`` > 0 the move begins that long before the previous one ends (and so ends
        ``lead_s`` earlier); it is clipped so that segments still begin in order.
        """
        if lead_s > 0.0 or self.begin_s:
            if not self.begin_s:
                self.begin_s = list(self.t_s[:-1])
            floor = self.begin_s[-1] if self.begin_s else self.t_s[-1]
            begin = max(self.t_s[-1] - float(lead_s), floor + 1e-3)
            begin = min(begin, self.t_s[-1])
            self.begin_s.append(begin)
            self.t_s.append(max(begin + float(duration_s), self.t_s[-1] + 1e-3))
        else:
            self.t_s.append(self.t_s[-1] + float(duration_s))
        self.position_m.append(
            self.position_m[-1] if position_m is None else np.asarray(position_m)
        )
        self.rotation.append(self.rotation[-1] if rotation is None else rotation)
        self.width_m.append(self.width_m[-1] if width_m is None else float(width_m))
        return self

    def hold(self, duration_s: float) -> Trajectory:
        return self.to(duration_s)

    @property
    def position(self) -> np.ndarray:
        return self.position_m[-1]

    @property
    def orientation(self) -> Rotation:
        return self.rotation[-1]

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses ``T_world_tcp`` (N, 4, 4) and widths (N,) at times ``t_s`` (held outside the span)."""
        t = np.asarray(t_s, dtype=np.float64)
        if self.begin_s:
            return self._sample_superposed(t)
        knots = np.asarray(self.t_s)
        i = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
        span = knots[i + 1] - knots[i]
        s = min_jerk((t - knots[i]) / np.where(span > 0, span, 1.0))
        p = np.stack(self.position_m)
        pos = p[i] + s[:, None] * (p[i + 1] - p[i])
        widths = np.asarray(self.width_m)
        width = widths[i] + s * (widths[i + 1] - widths[i])
        quats = Rotation.concatenate(self.rotation)
        # Geodesic interpolation: R_i * exp(s * log(R_i^-1 R_{i+1})).
        delta = (quats[i].inv() * quats[i + 1]).as_rotvec()
        rot = quats[i] * Rotation.from_rotvec(s[:, None] * delta)
        pos = pos + self._sway(t)
        return make_T(rot.as_matrix(), pos), width

    def _sample_superposed(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every finished segment's whole displacement plus the running ones' partial ones."""
        ends = np.asarray(self.t_s[1:])
        begins = np.asarray(self.begin_s)
        p = np.stack(self.position_m)
        widths = np.asarray(self.width_m)
        quats = Rotation.concatenate(self.rotation)
        deltas = (quats[:-1].inv() * quats[1:]).as_rotvec()
        done = np.searchsorted(ends, t, side="right")  # segments over by t; waypoint index too
        pos, width = p[done].copy(), widths[done].copy()
        rot = quats[done]
        # Segments begin in order, so the running ones at t are done, done + 1, ... while begun.
        depth = int(np.max(np.searchsorted(begins, ends, side="left") - np.arange(len(ends))))
        for j in range(max(depth, 1)):
            k = done + j
            live = k < len(ends)
            kk = np.where(live, k, 0)
            live &= begins[kk] <= t
            span = ends[kk] - begins[kk]
            s = np.where(live, min_jerk((t - begins[kk]) / span), 0.0)
            pos += s[:, None] * (p[kk + 1] - p[kk])
            width += s * (widths[kk + 1] - widths[kk])
            rot = rot * Rotation.from_rotvec(s[:, None] * deltas[kk])
        return make_T(rot.as_matrix(), pos + self._sway(t)), width

    def _sway(self, t: np.ndarray) -> np.ndarray:
        """A sum of slow sinusoids, ~1 mm, different per arm, deterministic by ``sway_seed``."""
        rng = np.random.default_rng(self.sway_seed)
        freq = rng.uniform(0.2, 1.5, size=(3, 3))
        phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        amp = rng.uniform(0.2e-3, 0.6e-3, size=(3, 3))
        return np.einsum("kd,nkd->nd", amp, np.sin(2 * np.pi * freq * t[:, None, None] + phase))

"""Rotation maths of the orientation filter: an error state around a nominal rotation.

Conventions, stated once:

- Quaternions are scalar-last ``(x, y, z, w)`` (scipy's order) and Hamilton: ``qmul(a, b)`` is the
  rotation ``b`` followed by ``a``, as scipy's ``Rotation(a) * Rotation(b)``.
- Errors and rates live in the *parent* (universe or world) frame, as left perturbations:
  ``R = Exp(delta) R_nominal``; angular velocity ``w`` and acceleration ``alpha`` are in the parent
  frame, so over ``h`` seconds ``R' = Exp(w h + alpha h^2 / 2) R``.
- A measurement's residual is ``Log(R_measured R_predicted^-1)``: a rotation vector, length the
  angle in radians, always the short way round (so a flip of 180 degrees has residual ~pi).

The error dynamics are the kinematic chain of :mod:`umi_ingest.fusion.chain` on each axis. The exact
error dynamics add ``w x delta``, a rotation of the error by ``w h`` per step (about a degree per
step at the fastest wrist turns and VIVE rates); dropping it keeps the covariance isotropic and
shared by the axes.

The per-step functions work on Python floats: the filters call them ~10^5 times per tracker, where a
scipy ``Rotation`` per step would cost ~10 us each. They are the same maths as scipy's
``from_rotvec`` / ``as_rotvec`` / ``*`` (checked by the tests); batches use scipy directly.
"""

from __future__ import annotations

import math

__all__ = ["Quat", "qmul", "qconj", "qexp", "qlog", "qnormalize", "predict_rotation"]

Quat = tuple[float, float, float, float]


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` (apply ``b``, then ``a``)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def qconj(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return (-q[0], -q[1], -q[2], q[3])


def qexp(vx: float, vy: float, vz: float) -> Quat:
    """Rotation vector (radians) to unit quaternion."""
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    if angle < 1e-8:
        # sin(a/2)/a ~ 1/2 - a^2/48: the series keeps full precision near zero.
        s = 0.5 - angle * angle / 48.0
    else:
        s = math.sin(0.5 * angle) / angle
    return (vx * s, vy * s, vz * s, math.cos(0.5 * angle))


def qlog(q: Quat) -> tuple[float, float, float]:
    """Unit quaternion to rotation vector, angle in [0, pi] (the short way round)."""
    x, y, z, w = q
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-8:
        f = 2.0 / w
    else:
        f = 2.0 * math.atan2(n, w) / n
    return (x * f, y * f, z * f)


def qnormalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def predict_rotation(q: Quat, w, alpha, h: float) -> Quat:
    """Nominal rotation after ``h`` seconds at angular velocity ``w`` and acceleration ``alpha``."""
    hh = 0.5 * h * h
    return qmul(
        qexp(w[0] * h + alpha[0] * hh, w[1] * h + alpha[1] * hh, w[2] * h + alpha[2] * hh), q
    )

"""The calibration hash of a tracker's two extrinsics (re-exported by :mod:`schemas.session`)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np


def _canonical_matrix(T: Any, name: str) -> list[list[float]]:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    # "+ 0.0" turns -0.0 (also what rounding a tiny negative gives) into 0.0: equal matrices must
    # hash equally whatever the sign of their zeros.
    return [[round(float(v), 9) + 0.0 for v in row] for row in a]


def calibration_hash(T_tracker_tcp: Any, T_tracker_camera: Any) -> str:
    """``"sha256:"`` + hex SHA-256 of the canonical JSON of a tracker's two extrinsics.

    Canonical JSON: ``json.dumps({"T_tracker_tcp": A, "T_tracker_camera": B}, sort_keys=True,
    separators=(",", ":"))`` where ``A`` and ``B`` are the 4x4 matrices as nested lists (row-major)
    of Python floats rounded to 9 decimals (``round(x, 9)``, so 1 is written ``1.0``), with -0.0
    written as 0.0; UTF-8 encoded. Rounding makes the hash survive a JSON round trip of the
    matrices at any reasonable precision. Raises ``ValueError`` unless both are finite 4x4.
    """
    payload = json.dumps(
        {
            "T_tracker_tcp": _canonical_matrix(T_tracker_tcp, "T_tracker_tcp"),
            "T_tracker_camera": _canonical_matrix(T_tracker_camera, "T_tracker_camera"),
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    return "sha256:" + hashlib.sha256(payload.encode("utf-8")).hexdigest()

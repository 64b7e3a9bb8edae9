"""Semantic checks of session.json: what its JSON Schema cannot express.

Step 3 of the validation order in :mod:`schemas.session`: uniqueness, cross references between
cameras, trackers and grippers, calibration hashes, rotations, principal points, file references.
"""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any, TypeGuard

import numpy as np

from schemas.poses import is_rotation
from schemas.problems import Problem
from schemas.session_hash import calibration_hash
from schemas.session_jsonschema import _field_of, json_path

# Calibration matrices are computed in float64 and written with many digits; 1e-5 still forgives
# a matrix typed in with 6 decimals.
ROTATION_TOL = 1e-5

_GRIPPER_ROLE_SIDE = {"right_gripper": "right", "left_gripper": "left"}

_HASH = re.compile(r"sha256:[0-9a-f]{64}")


def _is_num(x: Any) -> TypeGuard[int | float]:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _str(entry: dict[str, Any], key: str) -> str | None:
    """``entry[key]`` when it is a string (the schema reports it otherwise), else None."""
    value = entry.get(key)
    return value if isinstance(value, str) else None


def _items(doc: dict[str, Any], key: str) -> list[tuple[int, dict[str, Any]]]:
    """(index, entry) of the dict entries of list field ``key``; anything else is skipped."""
    seq = doc.get(key)
    if not isinstance(seq, list):
        return []
    return [(i, e) for i, e in enumerate(seq) if isinstance(e, dict)]


def _matrix(value: Any) -> np.ndarray | None:
    """A 4x4 float array, or None when ``value`` is not a 4x4 list of numbers."""
    if not (isinstance(value, list) and len(value) == 4):
        return None
    if not all(isinstance(r, list) and len(r) == 4 and all(map(_is_num, r)) for r in value):
        return None
    return np.asarray(value, dtype=np.float64)


def _is_safe_relpath(rel: str) -> bool:
    """Relative, '/'-separated, and inside the session directory."""
    p = PurePosixPath(rel)
    return not (
        p.is_absolute() or "\\" in rel or re.match(r"^[A-Za-z]:", rel) or ".." in p.parts
    ) and bool(p.parts)


class _Semantic:
    def __init__(self, doc: dict[str, Any], file: str, session_dir: Path | None):
        self.doc, self.file, self.session_dir = doc, file, session_dir
        self.problems: list[Problem] = []

    def add(self, parts: list[Any], message: str, field: str | None = None) -> None:
        f = _field_of(parts) if field is None else field
        self.problems.append(Problem(self.file, json_path(parts), f, message))

    def run(self) -> list[Problem]:
        self.recorded_at()
        self.cameras()
        self.trackers()
        self.grippers()
        self.sides()
        self.clock_offsets()
        self.files()
        return self.problems

    def recorded_at(self) -> None:
        value = self.doc.get("recorded_at_utc")
        if isinstance(value, str) and value:
            try:
                datetime.fromisoformat(value)
            except ValueError:
                self.add(["recorded_at_utc"], f"{value!r} is not an ISO 8601 date-time")

    def unique(self, list_key: str, key: str, what: str) -> None:
        first: dict[Any, int] = {}
        for i, entry in _items(self.doc, list_key):
            value = entry.get(key)
            if not isinstance(value, str):
                continue
            if value in first:
                where = json_path([list_key, first[value], key])
                self.add([list_key, i, key], f"duplicate {what} {value!r} (also at {where})")
            else:
                first[value] = i

    def cameras(self) -> None:
        self.unique("cameras", "name", "camera name")
        self.unique("cameras", "serial", "camera serial")
        self.unique("cameras", "side", "camera side")
        for i, cam in _items(self.doc, "cameras"):
            intr = cam.get("intrinsics")
            if not isinstance(intr, dict):
                continue
            for c, size_key in (("cx", "width"), ("cy", "height")):
                value, size = intr.get(c), intr.get(size_key)
                if _is_num(value) and _is_num(size) and not 0 <= value <= size:
                    self.add(
                        ["cameras", i, "intrinsics", c],
                        f"principal point {c}={value} is outside the image (0..{size} px)",
                    )

    def trackers(self) -> None:
        self.unique("trackers", "serial", "tracker serial")
        first_role: dict[str, int] = {}
        for i, tr in _items(self.doc, "trackers"):
            role = _str(tr, "role")
            if role is not None and role != "spare":
                if role in first_role:
                    where = json_path(["trackers", first_role[role], "role"])
                    self.add(
                        ["trackers", i, "role"],
                        f"role {role!r} is taken twice (also at {where}); only 'spare' may repeat",
                    )
                else:
                    first_role[role] = i
            ext = tr.get("extrinsics")
            # A calibration recording is what the extrinsics are computed from.
            calibrating = self.doc.get("purpose") == "calibration"
            if role in _GRIPPER_ROLE_SIDE and "extrinsics" not in tr and not calibrating:
                self.add(
                    ["trackers", i, "extrinsics"],
                    f"a tracker with role {role!r} needs extrinsics "
                    "(T_tracker_tcp, T_tracker_camera, calibration_hash)",
                )
            if isinstance(ext, dict):
                self.extrinsics(["trackers", i, "extrinsics"], ext)

    def extrinsics(self, parts: list[Any], ext: dict[str, Any]) -> None:
        matrices = {}
        for key in ("T_tracker_tcp", "T_tracker_camera"):
            T = _matrix(ext.get(key))
            if T is None:
                continue
            matrices[key] = T
            if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9, rtol=0.0):
                self.add([*parts, key], f"bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
            R = T[:3, :3]
            if not is_rotation(R, tol=ROTATION_TOL):
                err = float(np.abs(R.T @ R - np.eye(3)).max())
                self.add(
                    [*parts, key],
                    "rotation block is not orthonormal with determinant +1 "
                    f"(max |R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.6g})",
                )
        found = ext.get("calibration_hash")
        if len(matrices) == 2 and isinstance(found, str) and _HASH.fullmatch(found):
            expected = calibration_hash(matrices["T_tracker_tcp"], matrices["T_tracker_camera"])
            if found != expected:
                self.add(
                    [*parts, "calibration_hash"],
                    f"calibration_hash does not match the matrices: they hash to {expected}, "
                    f"the file says {found}",
                )

    def grippers(self) -> None:
        self.unique("grippers", "side", "gripper side")
        tag_owner: dict[int, int] = {}
        for i, g in _items(self.doc, "grippers"):
            source = g.get("width_source")
            if source == "finger_tags":
                for key in ("tag_ids", "tag_size_m"):
                    if key not in g:
                        self.add(["grippers", i, key], f"width_source 'finger_tags' needs {key}")
            if source == "encoder" and "encoder_log" not in g:
                self.add(["grippers", i, "encoder_log"], "width_source 'encoder' needs encoder_log")
            ids = g.get("tag_ids")
            if isinstance(ids, list) and all(isinstance(x, int) for x in ids):
                if len(ids) == 2 and ids[0] == ids[1]:
                    self.add(["grippers", i, "tag_ids"], f"the two finger tags share id {ids[0]}")
                for tag in set(ids):
                    if tag in tag_owner and tag_owner[tag] != i:
                        where = json_path(["grippers", tag_owner[tag], "tag_ids"])
                        self.add(
                            ["grippers", i, "tag_ids"], f"tag id {tag} is also used at {where}"
                        )
                    tag_owner.setdefault(tag, i)
            rng = g.get("width_range_m")
            if isinstance(rng, list) and len(rng) == 2 and all(map(_is_num, rng)):
                if not rng[0] < rng[1]:
                    self.add(["grippers", i, "width_range_m"], f"min must be < max, got {rng}")
            cal = g.get("width_calibration")
            if isinstance(cal, dict):
                d0, d1 = cal.get("tag_distance_at_min_m"), cal.get("tag_distance_at_max_m")
                w0, w1 = cal.get("width_min_m"), cal.get("width_max_m")
                parts = ["grippers", i, "width_calibration"]
                if _is_num(d0) and _is_num(d1) and d0 == d1:
                    self.add(parts, "tag_distance_at_min_m equals tag_distance_at_max_m: no map")
                if _is_num(w0) and _is_num(w1) and not w0 < w1:
                    self.add(parts, f"width_min_m ({w0}) must be < width_max_m ({w1})")

    def sides(self) -> None:
        cams = {_str(c, "side"): i for i, c in _items(self.doc, "cameras")}
        grips = {_str(g, "side"): i for i, g in _items(self.doc, "grippers")}
        trackers: dict[str | None, int] = {
            _GRIPPER_ROLE_SIDE[t["role"]]: i
            for i, t in _items(self.doc, "trackers")
            if _str(t, "role") in _GRIPPER_ROLE_SIDE
        }
        parts: dict[str, tuple[dict[str | None, int], str]] = {
            "cameras": (cams, "a camera"),
            "trackers": (trackers, "a tracker with role '{side}_gripper'"),
            "grippers": (grips, "a grippers[] entry"),
        }
        sides = [s for s in ("right", "left") if s in cams or s in grips or s in trackers]
        for side in sides:
            have = [
                json_path([key, index[side]]) for key, (index, _) in parts.items() if side in index
            ]
            for key, (index, what) in parts.items():
                if side not in index and isinstance(self.doc.get(key), list):
                    self.add(
                        [key],
                        f"side {side!r} lacks {what.format(side=side)} "
                        f"(it is referenced by {', '.join(have)})",
                    )

    def clock_offsets(self) -> None:
        offsets = self.doc.get("clock_offsets")
        if not isinstance(offsets, dict):
            return
        names = {_str(c, "name") for _, c in _items(self.doc, "cameras")}
        for name in offsets:
            if name not in names:
                self.add(["clock_offsets", name], f"no camera is named {name!r}")

    def file_refs(self) -> list[tuple[list[Any], str]]:
        """(JSON path parts, relative path) of every file session.json names."""
        refs: list[tuple[list[Any], str]] = []
        named = {
            "cameras": ("video_file", "timestamps_file"),
            "trackers": ("pose_log",),
            "grippers": ("encoder_log",),
        }
        for list_key, keys in named.items():
            for i, entry in _items(self.doc, list_key):
                refs += [([list_key, i, k], entry[k]) for k in keys if k in entry]
        if "events_file" in self.doc:
            refs.append((["events_file"], self.doc["events_file"]))
        return [(p, r) for p, r in refs if isinstance(r, str) and r]

    def files(self) -> None:
        first: dict[str, list[Any]] = {}
        for parts, rel in self.file_refs():
            if not _is_safe_relpath(rel):
                self.add(parts, f"{rel!r} must be a relative path inside the session directory")
                continue
            norm = str(PurePosixPath(rel))
            if norm in first:
                self.add(parts, f"{rel!r} is also referenced at {json_path(first[norm])}")
            first.setdefault(norm, parts)
            if self.session_dir is not None and not (self.session_dir / rel).is_file():
                self.add(parts, f"referenced file {rel!r} does not exist in {self.session_dir}")

"""session.json of a raw session (format v1): calibration hash, validation, loading.

Spec: ``schemas/raw_session_v1.md``; structure: ``schemas/json/session_v1.schema.json``.

Validation reports every problem at once, as :class:`~schemas.problems.Problem` objects located
by JSON path (``$.trackers[1].role``) or by CSV line. It runs in this order:

1. the version gate: a ``schema_version`` of another major version is one Problem naming both
   versions, and nothing else is checked (the rest of the schema may not apply);
2. JSON Schema (draft 2020-12), every error. Unknown fields are errors for the minor version this
   reader knows, and tolerated for a newer minor version of the same major (minor versions only
   add optional fields);
3. semantic checks the schema cannot express: uniqueness, cross references between cameras,
   trackers and grippers, calibration hashes, rotations, principal points, file references;
4. (:func:`validate_session_dir` only) the CSV files themselves, row by row, and a few cheap
   cross-file checks.

Semantic checks look only at the parts of the document that have the right types, so a broken
document still gets every check that can run, and nothing here raises on bad input.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator

from schemas import raw_logs
from schemas.poses import is_rotation
from schemas.problems import Problem, ValidationError
from schemas.versioning import SESSION, check_version, parse_version

__all__ = [
    "SCHEMA_PATH",
    "SESSION_FILE",
    "ROTATION_TOL",
    "session_schema",
    "calibration_hash",
    "validate_session_json",
    "load_session",
    "validate_session_dir",
]

SCHEMA_PATH = Path(__file__).parent / "json" / "session_v1.schema.json"
SESSION_FILE = "session.json"
# Calibration matrices are computed in float64 and written with many digits; 1e-5 still forgives
# a matrix typed in with 6 decimals.
ROTATION_TOL = 1e-5
# Encoder widths beyond the mechanical range by more than this are a unit or scale error.
ENCODER_RANGE_SLACK_M = 0.01

_GRIPPER_ROLE_SIDE = {"right_gripper": "right", "left_gripper": "left"}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_HASH = re.compile(r"sha256:[0-9a-f]{64}")


@functools.cache
def session_schema() -> dict:
    """The JSON Schema of session.json (parsed once)."""
    return json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))


@functools.cache
def _validator() -> Draft202012Validator:
    return Draft202012Validator(session_schema())


# --------------------------------------------------------------------------------------------
# Calibration hash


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


# --------------------------------------------------------------------------------------------
# JSON paths and schema errors


def json_path(parts: Any) -> str:
    """``["trackers", 1, "role"]`` -> ``"$.trackers[1].role"``."""
    out = "$"
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        elif _IDENT.fullmatch(str(p)):
            out += f".{p}"
        else:
            out += f"[{json.dumps(str(p))}]"
    return out


def _field_of(parts: Any) -> str:
    """The nearest key in a path: ``[..., "tag_ids", 1]`` -> ``"tag_ids"``."""
    for p in reversed(list(parts)):
        if isinstance(p, str):
            return p
    return ""


class _NonFinite(str):
    """A bare NaN / Infinity / -Infinity in the JSON text (Python accepts them, JSON does not)."""


def _short(value: Any, limit: int = 60) -> str:
    text = json.dumps(value) if not isinstance(value, _NonFinite) else str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


_JSON_TYPE = {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}


def _json_type(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    return _JSON_TYPE.get(type(value), type(value).__name__)


def _schema_message(err) -> str:
    v, vv, inst = err.validator, err.validator_value, err.instance
    if v == "type":
        wanted = " or ".join(vv) if isinstance(vv, list) else vv
        return f"expected {wanted}, got {_json_type(inst)} {_short(inst)}"
    if v == "enum":
        return f"{_short(inst)} is not one of {', '.join(json.dumps(x) for x in vv)}"
    if v == "const":
        msg = f"expected {json.dumps(vv)}, got {_short(inst)}"
        if "then" in err.schema_path and "distortion" in err.path:
            msg += " (distortion_model 'none' takes no distortion)"
        return msg
    if v == "pattern":
        return f"{_short(inst)} does not match the pattern {vv}"
    if v in ("minItems", "maxItems"):
        bound = "at least" if v == "minItems" else "at most"
        return f"expected {bound} {vv} item(s), got {len(inst)}"
    if v in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        op = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<"}[v]
        return f"must be {op} {vv}, got {_short(inst)}"
    if v == "minLength" and vv == 1:
        return "must not be empty"
    return err.message if len(err.message) <= 200 else err.message[:197] + "..."


def _schema_problems(doc: Any, file: str, tolerate_unknown: bool) -> list[Problem]:
    problems: list[Problem] = []
    seen: set[str] = set()

    def named(parts: list, message: str) -> None:
        # "required" and "additionalProperties" errors concern keys of an object: report each key
        # once, at its own path (jsonschema repeats a required error per missing key).
        where = json_path(parts)
        if where not in seen:
            seen.add(where)
            problems.append(Problem(file, where, str(parts[-1]), message))

    for err in _validator().iter_errors(doc):
        path = list(err.absolute_path)
        if isinstance(err.instance, _NonFinite):
            continue  # reported once by _nonfinite_problems
        if err.validator == "required" and isinstance(err.instance, dict):
            for name in err.validator_value:
                if name not in err.instance:
                    named([*path, name], "required field is missing")
        elif err.validator == "additionalProperties" and isinstance(err.instance, dict):
            if tolerate_unknown:
                continue
            known = err.schema.get("properties", {})
            for name in err.instance:
                if name not in known:
                    named(
                        [*path, name],
                        f"unknown field (not in session.json schema {SESSION}; a typo?)",
                    )
        else:
            problems.append(Problem(file, json_path(path), _field_of(path), _schema_message(err)))
    return problems


def _nonfinite_problems(doc: Any, file: str, path: list | None = None) -> list[Problem]:
    path = path or []
    if isinstance(doc, _NonFinite):
        return [Problem(file, json_path(path), _field_of(path), f"{doc} is not valid JSON")]
    out: list[Problem] = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _nonfinite_problems(v, file, [*path, k])
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _nonfinite_problems(v, file, [*path, i])
    return out


# --------------------------------------------------------------------------------------------
# Semantic checks


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _str(entry: dict, key: str) -> str | None:
    """``entry[key]`` when it is a string (the schema reports it otherwise), else None."""
    value = entry.get(key)
    return value if isinstance(value, str) else None


def _items(doc: dict, key: str) -> list[tuple[int, dict]]:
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
    def __init__(self, doc: dict, file: str, session_dir: Path | None):
        self.doc, self.file, self.session_dir = doc, file, session_dir
        self.problems: list[Problem] = []

    def add(self, parts: list, message: str, field: str | None = None) -> None:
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

    def extrinsics(self, parts: list, ext: dict) -> None:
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
        trackers = {
            _GRIPPER_ROLE_SIDE[t["role"]]: i
            for i, t in _items(self.doc, "trackers")
            if _str(t, "role") in _GRIPPER_ROLE_SIDE
        }
        parts = {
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

    def file_refs(self) -> list[tuple[list, str]]:
        """(JSON path parts, relative path) of every file session.json names."""
        refs: list[tuple[list, str]] = []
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
        first: dict[str, list] = {}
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


# --------------------------------------------------------------------------------------------
# Public API


def _version_gate(doc: dict, file: str) -> tuple[list[Problem], bool]:
    """(problems, newer_minor): a wrong major version is the only problem worth reporting."""
    version = doc.get("schema_version")
    if not isinstance(version, str):
        return [], False
    try:
        major, minor = parse_version(version)
    except ValueError:
        return [], False  # the schema's pattern reports it
    s_major, s_minor = parse_version(SESSION)
    if major != s_major:
        msg = (
            f"schema_version {version} is not supported: this reader supports {SESSION} "
            f"(major version {s_major} only)"
        )
        return [Problem(file, "$.schema_version", "schema_version", msg)], False
    return [], minor > s_minor


def validate_session_json(doc: dict, file: str, session_dir: Path | None = None) -> list[Problem]:
    """Every problem of a parsed session.json: version, JSON Schema, then semantic checks.

    ``file`` names the document in the Problems. With ``session_dir``, referenced files must
    exist in it. Never raises on bad input.
    """
    if not isinstance(doc, dict):
        return [Problem(file, "$", "", f"session.json must hold an object, got {_json_type(doc)}")]
    version_problems, newer_minor = _version_gate(doc, file)
    if version_problems:
        return version_problems
    session_dir = Path(session_dir) if session_dir is not None else None
    problems = _nonfinite_problems(doc, file)
    problems += _schema_problems(doc, file, tolerate_unknown=newer_minor)
    problems += _Semantic(doc, file, session_dir).run()
    return problems


def _read_session_json(file: Path) -> tuple[Any, list[Problem]]:
    """(parsed document or None, problems)."""
    name = str(file)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        return None, [Problem(name, "", "", "session.json not found")]
    except OSError as exc:
        return None, [Problem(name, "", "", f"cannot read session.json: {exc.strerror or exc}")]
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        return None, [Problem(name, f"line {line}", "", "not valid UTF-8")]
    try:
        return json.loads(text, parse_constant=_NonFinite), []
    except json.JSONDecodeError as exc:
        where = f"line {exc.lineno}, column {exc.colno}"
        return None, [Problem(name, where, "", f"invalid JSON: {exc.msg}")]
    except RecursionError:
        return None, [Problem(name, "", "", "invalid JSON: nested too deeply")]


def load_session(session_dir: str | Path) -> dict:
    """Read and validate ``SESSION_DIR/session.json``; return it as a dict.

    Raises :class:`~schemas.versioning.SchemaVersionError` for a missing, malformed or other-major
    ``schema_version``, and :class:`~schemas.problems.ValidationError` with every problem
    otherwise (a JSON syntax error names its line and column). The CSV files are not read: see
    :func:`validate_session_dir`.
    """
    session_dir = Path(session_dir)
    file = session_dir / SESSION_FILE
    doc, problems = _read_session_json(file)
    if problems:
        raise ValidationError(problems)
    if isinstance(doc, dict):
        check_version(doc.get("schema_version"), SESSION, file, "session.json")
    problems = validate_session_json(doc, str(file), session_dir)
    if problems:
        raise ValidationError(problems)
    return doc


def validate_session_dir(session_dir: str | Path) -> list[Problem]:
    """Every problem of a session directory: session.json, then each CSV it names, row by row.

    Cross-file checks: cameras must have frames; non-spare trackers must have rows, and gripper
    and reference trackers at least one trustworthy (valid, connected, Running_OK) row; tracker
    and encoder logs must overlap their camera's host time span; encoder widths must stay within
    the gripper's range (+-1 cm); events must alternate START then STOP / ABORT in time order.
    Video files are only checked for existence. Never raises on bad input.
    """
    session_dir = Path(session_dir)
    if not session_dir.is_dir():
        return [Problem(str(session_dir), "", "", "session directory does not exist")]
    file = session_dir / SESSION_FILE
    doc, problems = _read_session_json(file)
    if doc is None:
        return problems
    problems = validate_session_json(doc, str(file), session_dir)
    if not isinstance(doc, dict) or _version_gate(doc, str(file))[0]:
        return problems
    return problems + _CsvChecks(doc, session_dir).run()


class _CsvChecks:
    def __init__(self, doc: dict, session_dir: Path):
        self.doc, self.dir = doc, session_dir
        self.problems: list[Problem] = []
        self.camera_span: dict[str, tuple[str, int, int]] = {}  # side -> (name, t0, t1)

    def path(self, rel: Any) -> Path | None:
        if isinstance(rel, str) and _is_safe_relpath(rel) and (self.dir / rel).is_file():
            return self.dir / rel
        return None  # already reported by the semantic checks

    def add(self, file: Path, message: str, line: int | None = None, field: str = "") -> None:
        self.problems.append(Problem(str(file), f"line {line}" if line else "", field, message))

    def run(self) -> list[Problem]:
        self.cameras()
        self.trackers()
        self.encoders()
        self.events()
        return self.problems

    def overlap(self, file: Path, t: np.ndarray, side: str | None, what: str) -> None:
        if side not in self.camera_span or len(t) == 0:
            return
        name, c0, c1 = self.camera_span[side]
        t0, t1 = int(t.min()), int(t.max())
        if t1 < c0 or t0 > c1:
            self.add(
                file,
                f"{what} host_time_ns span [{t0}, {t1}] does not overlap camera {name!r} "
                f"[{c0}, {c1}]: wrong clock or unit?",
                field="host_time_ns",
            )

    def cameras(self) -> None:
        for _, cam in _items(self.doc, "cameras"):
            path = self.path(cam.get("timestamps_file"))
            if path is None:
                continue
            ts = raw_logs.read_timestamps_csv(path)
            self.problems += ts.problems
            if ts.n_data_rows == 0 and not ts.problems:
                self.add(path, "no frames")
            side = _str(cam, "side")
            if len(ts) and side is not None:
                t = ts.host_time_ns
                self.camera_span[side] = (str(cam.get("name")), int(t.min()), int(t.max()))

    def trackers(self) -> None:
        for _, tr in _items(self.doc, "trackers"):
            path = self.path(tr.get("pose_log"))
            if path is None:
                continue
            fmt = _str(tr, "pose_format")
            log = raw_logs.read_tracker_log(path, fmt if fmt in raw_logs.POSE_FORMATS else None)
            self.problems += log.problems
            role = _str(tr, "role")
            unusable = log.pose_format is None or (log.problems and len(log) == 0)
            if role == "spare" or unusable:
                continue
            if len(log) == 0:
                self.add(path, f"no pose rows for the {role} tracker")
            elif not log.trustworthy.any():
                self.add(
                    path,
                    f"no trustworthy pose (pose_valid=1, connected=1, tracking_result=200) "
                    f"in {len(log)} rows of the {role} tracker",
                )
            self.overlap(path, log.host_time_ns, _GRIPPER_ROLE_SIDE.get(role), "pose log")

    def encoders(self) -> None:
        for _, g in _items(self.doc, "grippers"):
            path = self.path(g.get("encoder_log"))
            if path is None:
                continue
            enc = raw_logs.read_encoder_csv(path)
            self.problems += enc.problems
            if len(enc) == 0:
                if not enc.problems:
                    self.add(path, "no encoder rows")
                continue
            rng = g.get("width_range_m")
            if isinstance(rng, list) and len(rng) == 2 and all(map(_is_num, rng)):
                lo, hi = rng[0] - ENCODER_RANGE_SLACK_M, rng[1] + ENCODER_RANGE_SLACK_M
                out = np.flatnonzero((enc.width_m < lo) | (enc.width_m > hi))
                if len(out):
                    i = out[0]
                    self.add(
                        path,
                        f"{len(out)} width(s) outside width_range_m {rng} by more than "
                        f"{ENCODER_RANGE_SLACK_M} m, first {enc.width_m[i]} (metres expected)",
                        line=int(enc.line[i]),
                        field="width_m",
                    )
            self.overlap(path, enc.host_time_ns, _str(g, "side"), "encoder log")

    def events(self) -> None:
        path = self.path(self.doc.get("events_file"))
        if path is None:
            return
        ev = raw_logs.read_events_csv(path)
        self.problems += ev.problems
        if ev.n_out_of_order:
            self.add(path, f"{ev.n_out_of_order} event(s) out of time order", field="host_time_ns")
        open_line: int | None = None
        for name, line in zip(ev.event.tolist(), ev.line.tolist(), strict=True):
            if name == "START":
                if open_line is not None:
                    self.add(
                        path,
                        f"START while the episode started at line {open_line} is still open",
                        line=line,
                        field="event",
                    )
                open_line = line
            else:
                if open_line is None:
                    self.add(path, f"{name} with no open episode", line=line, field="event")
                open_line = None
        if open_line is not None:
            self.add(
                path, "START is never followed by STOP or ABORT", line=open_line, field="event"
            )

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

import json
from pathlib import Path
from typing import Any

from schemas.problems import Problem, ValidationError
from schemas.session_checks import ROTATION_TOL, _Semantic
from schemas.session_dir import ENCODER_RANGE_SLACK_M as ENCODER_RANGE_SLACK_M
from schemas.session_dir import _CsvChecks
from schemas.session_hash import calibration_hash
from schemas.session_jsonschema import (
    SCHEMA_PATH,
    _json_type,
    _NonFinite,
    _nonfinite_problems,
    _schema_problems,
    session_schema,
)
from schemas.session_jsonschema import json_path as json_path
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

SESSION_FILE = "session.json"

# --------------------------------------------------------------------------------------------
# Public API


def _version_gate(doc: dict[str, Any], file: str) -> tuple[list[Problem], bool]:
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


def validate_session_json(doc: Any, file: str, session_dir: Path | None = None) -> list[Problem]:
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


def load_session(session_dir: str | Path) -> dict[str, Any]:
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
    if problems or not isinstance(doc, dict):  # not an object: one of the problems
        raise ValidationError(problems)
    return doc


def validate_session_dir(session_dir: str | Path) -> list[Problem]:
    """Every problem of a session directory: session.json, then each CSV it names, row by row.

    Cross-file checks: cameras must have frames; non-spare trackers must have rows, and gripper
    and reference trackers at least one trustworthy (valid, connected, Running_OK) row; tracker
    and encoder logs must overlap their camera's host time span; encoder widths must stay within
    the gripper's range (+-1 cm); events must alternate START then STOP / ABORT in time order;
    each video must open, be whole (its packets read, not decoded: ``schemas.video_probe``) and
    have as many frames as its timestamps file has rows; every ``trackers/*.csv`` must be a
    tracker session.json names. Never raises on bad input.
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

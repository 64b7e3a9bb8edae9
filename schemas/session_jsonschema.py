"""session.json against its JSON Schema: the schema, JSON paths, and the schema's Problems.

Step 2 of the validation order in :mod:`schemas.session`, which re-exports the public names.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from typing import Any, cast

from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError

from schemas.problems import Problem
from schemas.versioning import SESSION

SCHEMA_PATH = Path(__file__).parent / "json" / "session_v1.schema.json"

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@functools.cache
def session_schema() -> dict[str, Any]:
    """The JSON Schema of session.json (parsed once)."""
    schema: dict[str, Any] = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    return schema


@functools.cache
def _validator() -> Draft202012Validator:
    return Draft202012Validator(session_schema())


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


def _schema_message(err: ValidationError) -> str:
    # The stubs allow "Unset" for errors built by hand; iter_errors sets both to the JSON values.
    v, vv, inst = err.validator, cast(Any, err.validator_value), cast(Any, err.instance)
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

    def named(parts: list[str | int], message: str) -> None:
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


def _nonfinite_problems(doc: Any, file: str, path: list[str | int] | None = None) -> list[Problem]:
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

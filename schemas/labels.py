"""Labels sidecar v1: task clips and fine-grained steps of one episode (``schemas/labels_v1.md``).

Frame ranges are half-open ``[frame_start, frame_end)`` in episode frame indices (the k-th message
of the episode's camera topic is frame k). The sidecar sits next to the MCAP, which is never
rewritten: ``EPISODE.mcap`` -> ``EPISODE.labels.json``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from os import PathLike
from pathlib import Path
from typing import Any, cast

import jsonschema

from schemas.atomic import write_text_atomic
from schemas.problems import Problem, ValidationError
from schemas.versioning import LABELS, check_version

__all__ = [
    "PRIMITIVES",
    "HANDS",
    "UNKNOWN_OBJECT",
    "SCHEMA_PATH",
    "CLIP_FIELDS",
    "STEP_FIELDS",
    "labels_path_for",
    "load_labels",
    "save_labels",
    "validate_labels",
    "render_sentence",
    "step_at_frame",
]

PRIMITIVES = (
    "reach",
    "grasp",
    "lift",
    "move",
    "place",
    "release",
    "wipe",
    "shake",
    "press",
    "pour",
    "open",
    "close",
    "fold",
    "other",
)
HANDS = ("right", "left", "both")
UNKNOWN_OBJECT = "unknown"

# Fields a person may edit, per record kind; `provenance.edited_fields` names them.
CLIP_FIELDS = ("clip_id", "frame_start", "frame_end", "task_id", "instruction")
STEP_FIELDS = (
    "clip_id",
    "frame_start",
    "frame_end",
    "hand",
    "object",
    "primitive",
    "sentence",
    "variants",
)

_EDITABLE = frozenset(CLIP_FIELDS) | frozenset(STEP_FIELDS)

SCHEMA_PATH = Path(__file__).parent / "json" / "labels_v1.schema.json"
_KIND = "labels"


def labels_path_for(episode_path: str | PathLike[str]) -> Path:
    """The sidecar of an episode: ``dir/EPISODE.mcap`` -> ``dir/EPISODE.labels.json``."""
    p = Path(episode_path)
    return p.with_name(p.stem + ".labels.json")


@lru_cache(maxsize=1)
def _validator() -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))


def _json_path(parts: Any) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts)


def _schema_problem(err: jsonschema.ValidationError, file: str) -> Problem:
    path = list(err.absolute_path)
    field = next((p for p in reversed(path) if isinstance(p, str)), "")
    message = err.message
    if err.validator == "required":
        # jsonschema words it "'x' is a required property"; name the field for grep-ability.
        missing = message.split("'")[1] if message.count("'") >= 2 else ""
        field, message = missing or field, f"missing required field '{missing}'"
    elif err.validator == "enum":
        allowed = cast(list[Any], err.validator_value)  # the stubs also allow "Unset"
        message = f"{err.instance!r} is not one of: {', '.join(map(str, allowed))}"
    elif err.validator == "pattern" and err.validator_value == "\\S":
        message = "empty text"
    elif err.validator == "pattern" and err.validator_value == "^[A-Za-z0-9_-]+$":
        message = f"{err.instance!r} is not a valid id (letters, digits, '_' and '-' only)"
    return Problem(file, _json_path(path), field, message)


def _frame_range(rec: dict[str, Any]) -> tuple[int, int] | None:
    a, b = rec.get("frame_start"), rec.get("frame_end")
    if isinstance(a, int) and isinstance(b, int):
        return None if isinstance(a, bool) or isinstance(b, bool) else (a, b)
    return None


def _check_ids(records: list[Any], kind: str, id_key: str, file: str) -> list[Problem]:
    problems: list[Problem] = []
    seen: dict[str, int] = {}
    for i, rec in enumerate(records):
        rid = rec.get(id_key) if isinstance(rec, dict) else None
        if not isinstance(rid, str):
            continue
        if rid in seen:
            problems.append(
                Problem(
                    file,
                    f"$.{kind}[{i}]",
                    id_key,
                    f"duplicate {id_key} {rid!r} (first at $.{kind}[{seen[rid]}])",
                )
            )
        else:
            seen[rid] = i
    return problems


def _check_ranges(
    records: list[Any], kind: str, frame_count: int | None, file: str
) -> list[Problem]:
    problems: list[Problem] = []
    for i, rec in enumerate(records):
        rng = _frame_range(rec) if isinstance(rec, dict) else None
        if rng is None:
            continue
        a, b = rng
        if b <= a:
            problems.append(
                Problem(
                    file,
                    f"$.{kind}[{i}]",
                    "frame_end",
                    f"empty range: frame_end {b} must be greater than frame_start {a}",
                )
            )
        if frame_count is not None and b > frame_count:
            problems.append(
                Problem(
                    file,
                    f"$.{kind}[{i}]",
                    "frame_end",
                    f"frame_end {b} is past the episode's {frame_count} frames",
                )
            )
    return problems


def _check_overlaps(records: list[Any], kind: str, id_key: str, file: str) -> list[Problem]:
    spans: list[tuple[int, int, int, Any]] = []
    for i, rec in enumerate(records):
        rng = _frame_range(rec) if isinstance(rec, dict) else None
        if rng is not None and rng[1] > rng[0]:
            spans.append((rng[0], rng[1], i, rec.get(id_key)))
    spans.sort()
    problems: list[Problem] = []
    for j, (a, b, i, rid) in enumerate(spans):
        for c, d, k, other in spans[j + 1 :]:
            if c >= b:  # sorted by start: nothing later can overlap [a, b)
                break
            problems.append(
                Problem(
                    file,
                    f"$.{kind}[{k}]",
                    "frame_start",
                    f"{kind[:-1]} {other!r} [{c}, {d}) overlaps {kind[:-1]} {rid!r} [{a}, {b}) "
                    f"at $.{kind}[{i}]",
                )
            )
    return problems


def _check_edited_fields(
    records: list[Any], kind: str, allowed: tuple[str, ...], file: str
) -> list[Problem]:
    problems: list[Problem] = []
    for i, rec in enumerate(records):
        prov = rec.get("provenance") if isinstance(rec, dict) else None
        fields = prov.get("edited_fields") if isinstance(prov, dict) else None
        if not isinstance(fields, list):
            continue
        for n, f in enumerate(fields):
            # Names outside both lists are the JSON Schema's to report; avoid saying it twice.
            if isinstance(f, str) and f in _EDITABLE and f not in allowed:
                problems.append(
                    Problem(
                        file,
                        f"$.{kind}[{i}].provenance.edited_fields[{n}]",
                        "edited_fields",
                        f"{f!r} is not a field of a {kind[:-1]} (expected one of: "
                        f"{', '.join(allowed)})",
                    )
                )
    return problems


def validate_labels(doc: Any, file: str | PathLike[str]) -> list[Problem]:
    """Every problem with a labels document, JSON Schema first, then the semantic rules.

    Raises :class:`~schemas.versioning.SchemaVersionError` for a missing or unknown major
    ``schema_version`` (nothing else can be judged then). Semantic rules: unique clip and step ids,
    non-empty ranges inside the episode, clips do not overlap, steps do not overlap (one frame has
    at most one step; both hands acting at once is ``hand: "both"``), a step names an existing clip
    and lies inside it, ``edited_fields`` name fields of the record they sit in.
    """
    file = str(file)
    if not isinstance(doc, dict):
        return [Problem(file, "$", "", f"expected a JSON object, got {type(doc).__name__}")]
    check_version(doc.get("schema_version"), LABELS, file, _KIND)

    errors = sorted(_validator().iter_errors(doc), key=lambda e: list(map(str, e.absolute_path)))
    problems = [_schema_problem(e, file) for e in errors]

    clips: list[Any] = doc["clips"] if isinstance(doc.get("clips"), list) else []
    steps: list[Any] = doc["steps"] if isinstance(doc.get("steps"), list) else []
    fc = doc.get("frame_count")
    frame_count = fc if isinstance(fc, int) and not isinstance(fc, bool) and fc > 0 else None

    problems += _check_ids(clips, "clips", "clip_id", file)
    problems += _check_ids(steps, "steps", "step_id", file)
    problems += _check_ranges(clips, "clips", frame_count, file)
    problems += _check_ranges(steps, "steps", frame_count, file)
    problems += _check_overlaps(clips, "clips", "clip_id", file)
    problems += _check_overlaps(steps, "steps", "step_id", file)
    problems += _check_edited_fields(clips, "clips", CLIP_FIELDS, file)
    problems += _check_edited_fields(steps, "steps", STEP_FIELDS, file)

    clip_ranges: dict[str, tuple[int, int] | None] = {}
    for c in clips:
        if isinstance(c, dict) and isinstance(c.get("clip_id"), str):
            # A duplicated id is reported once above; judge steps against its first clip.
            clip_ranges.setdefault(c["clip_id"], _frame_range(c))
    for i, step in enumerate(steps):
        if not isinstance(step, dict) or not isinstance(step.get("clip_id"), str):
            continue
        cid = step["clip_id"]
        if cid not in clip_ranges:
            problems.append(Problem(file, f"$.steps[{i}]", "clip_id", f"unknown clip_id {cid!r}"))
            continue
        srng, crng = _frame_range(step), clip_ranges[cid]
        if srng and crng and not (crng[0] <= srng[0] and srng[1] <= crng[1]):
            problems.append(
                Problem(
                    file,
                    f"$.steps[{i}]",
                    "frame_start",
                    f"step [{srng[0]}, {srng[1]}) is outside its clip {cid!r} "
                    f"[{crng[0]}, {crng[1]})",
                )
            )
    return problems


def load_labels(path: str | PathLike[str]) -> dict[str, Any]:
    """Read and validate a sidecar; raises :class:`ValidationError` listing every problem."""
    file = str(path)
    text = Path(path).read_text(encoding="utf-8")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValidationError([Problem(file, f"line {exc.lineno}", "", exc.msg)]) from None
    problems = validate_labels(doc, file)
    if problems or not isinstance(doc, dict):  # not an object: one of the problems
        raise ValidationError(problems)
    return doc


def save_labels(path: str | PathLike[str], doc: dict[str, Any], validate: bool = True) -> None:
    """Write a sidecar atomically (:mod:`schemas.atomic`), as sorted, indented JSON.

    Sorted keys and a fixed layout make re-saving an unchanged document byte-identical, so edits
    show as small diffs. With ``validate`` (the default) an invalid document raises
    :class:`ValidationError` and nothing is written.
    """
    path = Path(path)
    if validate:
        problems = validate_labels(doc, path)
        if problems:
            raise ValidationError(problems)
    write_text_atomic(path, json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n")


def step_at_frame(doc: dict[str, Any], frame: int) -> dict[str, Any] | None:
    """The step covering ``frame`` (steps do not overlap), or None for an unlabelled frame."""
    steps: list[dict[str, Any]] = doc.get("steps", [])
    for step in steps:
        if step["frame_start"] <= frame < step["frame_end"]:
            return step
    return None


# Verb phrase per primitive; "{obj}" is the object with its article.
_TEMPLATES = {
    "reach": "Reach for {obj}",
    "grasp": "Grasp {obj}",
    "lift": "Pick up {obj}",
    "move": "Move {obj}",
    "place": "Place {obj}",
    "release": "Release {obj}",
    "wipe": "Wipe {obj}",
    "shake": "Shake {obj}",
    "press": "Press {obj}",
    "pour": "Pour {obj}",
    "open": "Open {obj}",
    "close": "Close {obj}",
    "fold": "Fold {obj}",
    "other": "Manipulate {obj}",
}
_HAND_PHRASES = {
    "right": "using the right hand",
    "left": "using the left hand",
    "both": "using both hands",
}
_DETERMINERS = ("the ", "a ", "an ", "this ", "that ", "some ")


def render_sentence(primitive: str, object: str, hand: str) -> str:
    """The canonical step sentence, in RDT2's style: ``"Pick up the red cup using the right hand."``

    ``object`` ``"unknown"`` (or empty) renders as "the object"; an object that already starts with
    an article keeps it.
    """
    if primitive not in _TEMPLATES:
        raise ValueError(
            f"unknown primitive {primitive!r}; expected one of: {', '.join(PRIMITIVES)}"
        )
    if hand not in _HAND_PHRASES:
        raise ValueError(f"unknown hand {hand!r}; expected one of: {', '.join(HANDS)}")
    obj = " ".join(object.split())
    if not obj or obj.lower() == UNKNOWN_OBJECT:
        obj = "the object"
    elif not obj.lower().startswith(_DETERMINERS):
        obj = f"the {obj}"
    return f"{_TEMPLATES[primitive].format(obj=obj)} {_HAND_PHRASES[hand]}."

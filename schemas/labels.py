"""Labels sidecar v1: task clips and fine-grained steps of one episode (``schemas/labels_v1.md``).

Frame ranges are half-open ``[frame_start, frame_end)`` in episode frame indices (the k-th message
of the episode's camera topic is frame k). The sidecar sits next to the MCAP, which is never
rewritten: ``EPISODE.mcap`` -> ``EPISODE.labels.json``.

The document travels as typed frozen records: :class:`LabelsDocument` with its :class:`Source`,
:class:`Clip` s and :class:`Step` s, each step's :class:`Variants` and each record's
:class:`Provenance`. annotate builds and rewrites them, shard, the viewer and review read them,
all through :func:`load_labels` / :func:`save_labels`. Reading validates the parsed JSON first
(:func:`validate_labels`: the JSON Schema, then the rules across records) and reports every
problem at once with the file and its JSON path; records are built only from a valid document.
Keys this version does not know are kept in each record's ``extra`` and written back, so loading
and saving a sidecar gives the same bytes.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from os import PathLike
from pathlib import Path
from typing import ClassVar, TypeGuard

import jsonschema

from schemas._fields import Fields
from schemas.atomic import write_text_atomic
from schemas.problems import Problem, ValidationError
from schemas.versioning import LABELS, check_version

__all__ = [
    "PRIMITIVES",
    "HANDS",
    "UNKNOWN_OBJECT",
    "HUMAN",
    "SCHEMA_PATH",
    "CLIP_FIELDS",
    "STEP_FIELDS",
    "Provenance",
    "Variants",
    "Source",
    "Clip",
    "Step",
    "LabelsDocument",
    "labels_path_for",
    "load_labels",
    "save_labels",
    "validate_labels",
    "render_sentence",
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
HUMAN = "human"  # the labeler of a record a person made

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

JSONDict = dict[str, object]
Extra = Mapping[str, object]  # keys a record does not know, kept to be written back


def labels_path_for(episode_path: str | PathLike[str]) -> Path:
    """The sidecar of an episode: ``dir/EPISODE.mcap`` -> ``dir/EPISODE.labels.json``."""
    p = Path(episode_path)
    return p.with_name(p.stem + ".labels.json")


def _with_extra(doc: JSONDict, extra: Mapping[str, object]) -> JSONDict:
    """``doc`` and then the keys this version does not know (never overriding a known one)."""
    doc.update((k, v) for k, v in extra.items() if k not in doc)
    return doc


def _extra(f: Fields, known: tuple[str, ...]) -> dict[str, object]:
    return {k: v for k, v in f.doc.items() if k not in known}


# The records are built from a document validate_labels accepted, so Fields' checks cannot fail on
# user input; a TypeError from them is a gap between the JSON Schema and these records (a bug).
_BUG = TypeError


@dataclass(frozen=True)
class Provenance:
    """Who proposed a clip or step, and which of its fields a person changed since."""

    labeler: str  # the backend: "vlm:gemini-2.5-pro", "heuristic:motion-cues", "human"
    edited_fields: tuple[str, ...] = ()  # CLIP_FIELDS / STEP_FIELDS names; () when accepted as is
    reviewer: str | None = None  # pseudonymous id of the person who reviewed it
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = ("labeler", "edited_fields", "reviewer")

    @property
    def by_person(self) -> bool:
        """A person made or touched the record (labeler ``human``, a reviewer, edited fields)."""
        return bool(self.edited_fields) or self.labeler == HUMAN or self.reviewer is not None

    def to_json(self) -> JSONDict:
        doc: JSONDict = {"labeler": self.labeler, "edited_fields": list(self.edited_fields)}
        if self.reviewer is not None:
            doc["reviewer"] = self.reviewer
        return _with_extra(doc, self.extra)

    @classmethod
    def from_fields(cls, f: Fields) -> Provenance:
        return cls(
            labeler=f.text("labeler"),
            edited_fields=f.texts("edited_fields"),
            reviewer=f.opt_text("reviewer"),
            extra=_extra(f, cls._KEYS),
        )


@dataclass(frozen=True)
class Variants:
    """Language variants of a step's sentence (``annotate.augment``)."""

    rewrites: tuple[str, ...] = ()  # same meaning, other words (RDT2 used about 16)
    simplified: tuple[str, ...] = ()  # hand or object detail dropped (about 3)
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = ("rewrites", "simplified")

    def __len__(self) -> int:
        return len(self.rewrites) + len(self.simplified)

    def to_json(self) -> JSONDict:
        doc: JSONDict = {"rewrites": list(self.rewrites), "simplified": list(self.simplified)}
        return _with_extra(doc, self.extra)

    @classmethod
    def from_fields(cls, f: Fields) -> Variants:
        return cls(f.texts("rewrites"), f.texts("simplified"), _extra(f, cls._KEYS))


@dataclass(frozen=True)
class Source:
    """Where the episode came from: its session, its MCAP (relative to the sidecar), its task."""

    session_id: str
    episode_file: str  # relative to the sidecar's folder, or absolute
    episode_sha256: str | None = None  # "sha256:" + 64 hex, of the MCAP the labels were made on
    task_id: str | None = None
    brief: str | None = None
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = (
        "session_id",
        "episode_file",
        "episode_sha256",
        "task_id",
        "brief",
    )

    def to_json(self) -> JSONDict:
        doc: JSONDict = {"session_id": self.session_id, "episode_file": self.episode_file}
        for key, value in (
            ("episode_sha256", self.episode_sha256),
            ("task_id", self.task_id),
            ("brief", self.brief),
        ):
            if value is not None:
                doc[key] = value
        return _with_extra(doc, self.extra)

    @classmethod
    def from_fields(cls, f: Fields) -> Source:
        return cls(
            session_id=f.text("session_id"),
            episode_file=f.text("episode_file"),
            episode_sha256=f.opt_text("episode_sha256"),
            task_id=f.opt_text("task_id"),
            brief=f.opt_text("brief"),
            extra=_extra(f, cls._KEYS),
        )


@dataclass(frozen=True)
class Clip:
    """A task-level span ``[frame_start, frame_end)``."""

    clip_id: str
    frame_start: int
    frame_end: int
    task_id: str
    instruction: str  # "Wipe the table with the cloth."
    provenance: Provenance | None = None
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = (*CLIP_FIELDS, "provenance")

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "clip_id": self.clip_id,
            "frame_start": self.frame_start,
            "frame_end": self.frame_end,
            "task_id": self.task_id,
            "instruction": self.instruction,
        }
        if self.provenance is not None:
            doc["provenance"] = self.provenance.to_json()
        return _with_extra(doc, self.extra)

    @classmethod
    def from_fields(cls, f: Fields) -> Clip:
        return cls(
            clip_id=f.text("clip_id"),
            frame_start=f.integer("frame_start"),
            frame_end=f.integer("frame_end"),
            task_id=f.text("task_id"),
            instruction=f.text("instruction"),
            provenance=Provenance.from_fields(f.obj("provenance")) if f.has("provenance") else None,
            extra=_extra(f, cls._KEYS),
        )


@dataclass(frozen=True)
class Step:
    """A fine-grained step ``[frame_start, frame_end)`` inside its clip: one instruction."""

    step_id: str  # ``{episode_id}/{step_id}`` is its instruction key in shards
    clip_id: str
    frame_start: int
    frame_end: int
    hand: str  # one of HANDS
    object: str  # "red cup", or UNKNOWN_OBJECT
    primitive: str  # one of PRIMITIVES
    sentence: str  # by default render_sentence(primitive, object, hand)
    variants: Variants
    provenance: Provenance
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = (*STEP_FIELDS, "step_id", "provenance")

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "step_id": self.step_id,
            "clip_id": self.clip_id,
            "frame_start": self.frame_start,
            "frame_end": self.frame_end,
            "hand": self.hand,
            "object": self.object,
            "primitive": self.primitive,
            "sentence": self.sentence,
            "variants": self.variants.to_json(),
            "provenance": self.provenance.to_json(),
        }
        return _with_extra(doc, self.extra)

    @classmethod
    def from_fields(cls, f: Fields) -> Step:
        return cls(
            step_id=f.text("step_id"),
            clip_id=f.text("clip_id"),
            frame_start=f.integer("frame_start"),
            frame_end=f.integer("frame_end"),
            hand=f.text("hand"),
            object=f.text("object"),
            primitive=f.text("primitive"),
            sentence=f.text("sentence"),
            variants=Variants.from_fields(f.obj("variants")),
            provenance=Provenance.from_fields(f.obj("provenance")),
            extra=_extra(f, cls._KEYS),
        )


@dataclass(frozen=True)
class LabelsDocument:
    """One episode's sidecar (format v1). Build it, then :func:`save_labels` validates and writes."""

    episode_id: str
    frame_count: int  # frames in the episode, to check ranges without opening the MCAP
    source: Source
    clips: tuple[Clip, ...] = ()
    steps: tuple[Step, ...] = ()
    labeled_at_utc: str | None = None  # ISO 8601 time of the last save
    schema_version: str = LABELS
    extra: Extra = field(default_factory=dict)

    _KEYS: ClassVar[tuple[str, ...]] = (
        "schema_version",
        "episode_id",
        "frame_count",
        "labeled_at_utc",
        "source",
        "clips",
        "steps",
    )

    def step_at_frame(self, frame: int) -> Step | None:
        """The step covering ``frame`` (steps do not overlap), or None for an unlabelled frame."""
        return next((s for s in self.steps if s.frame_start <= frame < s.frame_end), None)

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "schema_version": self.schema_version,
            "episode_id": self.episode_id,
            "frame_count": self.frame_count,
        }
        if self.labeled_at_utc is not None:
            doc["labeled_at_utc"] = self.labeled_at_utc
        doc["source"] = self.source.to_json()
        doc["clips"] = [c.to_json() for c in self.clips]
        doc["steps"] = [s.to_json() for s in self.steps]
        return _with_extra(doc, self.extra)

    def dumps(self) -> str:
        """The sidecar's text: sorted keys and a fixed layout, so the same labels give the same
        bytes and edits show as small diffs."""
        return json.dumps(self.to_json(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"

    @classmethod
    def from_json(cls, doc: object, file: str | PathLike[str] = "") -> LabelsDocument:
        """A parsed sidecar, validated (:func:`validate_labels`); :class:`ValidationError` lists
        every problem, each with the file and its JSON path."""
        problems = validate_labels(doc, file)
        if problems:
            raise ValidationError(problems)
        f = Fields(doc, file, _BUG)
        return cls(
            schema_version=f.text("schema_version"),
            episode_id=f.text("episode_id"),
            frame_count=f.integer("frame_count"),
            labeled_at_utc=f.opt_text("labeled_at_utc"),
            source=Source.from_fields(f.obj("source")),
            clips=tuple(Clip.from_fields(c) for c in f.objs("clips")),
            steps=tuple(Step.from_fields(s) for s in f.objs("steps")),
            extra=_extra(f, cls._KEYS),
        )


@lru_cache(maxsize=1)
def _validator() -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))


def _json_path(parts: Iterable[str | int]) -> str:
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
        allowed = err.validator_value if isinstance(err.validator_value, list) else []
        message = f"{err.instance!r} is not one of: {', '.join(map(str, allowed))}"
    elif err.validator == "pattern" and err.validator_value == "\\S":
        message = "empty text"
    elif err.validator == "pattern" and err.validator_value == "^[A-Za-z0-9_-]+$":
        message = f"{err.instance!r} is not a valid id (letters, digits, '_' and '-' only)"
    return Problem(file, _json_path(path), field, message)


def _is_int(v: object) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _whole_floats(doc: Mapping[str, object], file: str) -> list[Problem]:
    """Frame numbers written as ``12.0``: JSON Schema counts them as integers, indices do not."""
    found: list[tuple[str, str, object]] = [("$", "frame_count", doc.get("frame_count"))]
    for kind in ("clips", "steps"):
        records = doc.get(kind)
        for i, rec in enumerate(records if isinstance(records, list) else []):
            if isinstance(rec, Mapping):
                found += [(f"$.{kind}[{i}]", k, rec.get(k)) for k in ("frame_start", "frame_end")]
    return [
        Problem(file, f"{where}.{key}", key, f"{v!r} is not of type 'integer' (no decimal point)")
        for where, key, v in found
        if isinstance(v, float) and v.is_integer()
    ]


def _frame_range(rec: object) -> tuple[int, int] | None:
    if not isinstance(rec, Mapping):
        return None
    a, b = rec.get("frame_start"), rec.get("frame_end")
    return (a, b) if _is_int(a) and _is_int(b) else None


def _rec_id(rec: object, key: str) -> str | None:
    rid = rec.get(key) if isinstance(rec, Mapping) else None
    return rid if isinstance(rid, str) else None


def _check_ids(records: list[object], kind: str, id_key: str, file: str) -> list[Problem]:
    problems: list[Problem] = []
    seen: dict[str, int] = {}
    for i, rec in enumerate(records):
        rid = _rec_id(rec, id_key)
        if rid is None:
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
    records: list[object], kind: str, frame_count: int | None, file: str
) -> list[Problem]:
    problems = []
    for i, rec in enumerate(records):
        rng = _frame_range(rec)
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


def _check_overlaps(records: list[object], kind: str, id_key: str, file: str) -> list[Problem]:
    spans: list[tuple[int, int, int, str | None]] = []
    for i, rec in enumerate(records):
        rng = _frame_range(rec)
        if rng is not None and rng[1] > rng[0]:
            spans.append((rng[0], rng[1], i, _rec_id(rec, id_key)))
    spans.sort(key=lambda s: s[:3])
    problems = []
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
    records: list[object], kind: str, allowed: tuple[str, ...], file: str
) -> list[Problem]:
    problems = []
    for i, rec in enumerate(records):
        prov = rec.get("provenance") if isinstance(rec, Mapping) else None
        fields = prov.get("edited_fields") if isinstance(prov, Mapping) else None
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


def _list(doc: Mapping[str, object], key: str) -> list[object]:
    v = doc.get(key)
    return v if isinstance(v, list) else []


def validate_labels(doc: object, file: str | PathLike[str]) -> list[Problem]:
    """Every problem with a parsed labels document, JSON Schema first, then the semantic rules.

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
    problems += _whole_floats(doc, file)

    clips, steps = _list(doc, "clips"), _list(doc, "steps")
    fc = doc.get("frame_count")
    frame_count = fc if _is_int(fc) and fc > 0 else None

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
        cid = _rec_id(c, "clip_id")
        if cid is not None:
            # A duplicated id is reported once above; judge steps against its first clip.
            clip_ranges.setdefault(cid, _frame_range(c))
    for i, step in enumerate(steps):
        cid = _rec_id(step, "clip_id")
        if cid is None:
            continue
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


def load_labels(path: str | PathLike[str]) -> LabelsDocument:
    """Read and validate a sidecar; raises :class:`ValidationError` listing every problem."""
    file = str(path)
    data = Path(path).read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:  # a bit flip, or not a sidecar at all
        line = data.count(b"\n", 0, exc.start) + 1
        raise ValidationError([Problem(file, f"line {line}", "", "not valid UTF-8")]) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        message = "empty file" if not text.strip() else exc.msg
        raise ValidationError([Problem(file, f"line {exc.lineno}", "", message)]) from None
    return LabelsDocument.from_json(doc, file)


def save_labels(path: str | PathLike[str], doc: LabelsDocument, validate: bool = True) -> None:
    """Write a sidecar atomically (:mod:`schemas.atomic`), as :meth:`LabelsDocument.dumps`.

    With ``validate`` (the default) an invalid document raises :class:`ValidationError` and nothing
    is written; without it a test can write a broken sidecar on purpose.
    """
    path = Path(path)
    if validate:
        problems = validate_labels(doc.to_json(), path)
        if problems:
            raise ValidationError(problems)
    write_text_atomic(path, doc.dumps())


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

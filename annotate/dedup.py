"""De-duplicate evaluation instructions against training instructions (RDT2 appendix B.5).

Readers (by content, so any file name works), each giving ``(key, text, where)`` items:
- a labels sidecar (JSON with ``schema_version`` and ``steps``): each step's sentence and variants,
  key ``{episode_id}/{step_id}[#rewrite-k|#simplified-k]``; each clip's instruction too;
- an instructions JSON object ``{key: text}`` (``instructions.json``; a list value gives ``key#k``);
- a TSV with a ``language`` (or ``instruction``) column and a header row (the LIBERO fixture), key
  ``{suite}/{bddl_file}`` when those columns exist, else the line number;
- anything else: plain text, one instruction per non-empty line (``#`` starts a comment line).

A test instruction is removed when (in this order) it is an exact duplicate of a training one after
``textsim.normalize``, a near duplicate (``textsim.near_duplicate``: similarity >= threshold, words
only added or dropped) of one, or a duplicate
(exact or near) of an earlier *test* instruction. The report names every removal, its reason, the
instruction it matched and the score.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

from annotate.textsim import NEAR_THRESHOLD, near_duplicate, normalize, similarity
from schemas.problems import Problem, ValidationError

__all__ = ["Item", "read_instructions", "dedup", "DedupResult"]


@dataclass(frozen=True)
class Item:
    key: str
    text: str
    where: str  # "file:line"


def _from_json(doc, file: str) -> list[Item]:
    items: list[Item] = []
    if isinstance(doc, dict) and "steps" in doc and "schema_version" in doc:
        ep = doc.get("episode_id", Path(file).stem)
        for i, c in enumerate(doc.get("clips", [])):
            if isinstance(c, dict) and isinstance(c.get("instruction"), str):
                items.append(Item(f"{ep}/{c.get('clip_id', i)}", c["instruction"], f"$.clips[{i}]"))
        for i, s in enumerate(doc.get("steps", [])):
            if not isinstance(s, dict):
                continue
            key = f"{ep}/{s.get('step_id', i)}"
            if isinstance(s.get("sentence"), str):
                items.append(Item(key, s["sentence"], f"$.steps[{i}].sentence"))
            variants = s["variants"] if isinstance(s.get("variants"), dict) else {}
            for kind in ("rewrites", "simplified"):
                for k, t in enumerate(variants.get(kind, []) or []):
                    if isinstance(t, str):
                        items.append(Item(f"{key}#{kind}-{k}", t, f"$.steps[{i}].variants.{kind}"))
        return items
    if isinstance(doc, dict):
        for key, value in doc.items():
            if isinstance(value, str):
                items.append(Item(str(key), value, f"$.{key}"))
            elif isinstance(value, list):
                for k, t in enumerate(value):
                    if isinstance(t, str):
                        items.append(Item(f"{key}#{k}", t, f"$.{key}[{k}]"))
            else:
                raise ValidationError(
                    [Problem(file, f"$.{key}", str(key), "expected a string or list of strings")]
                )
        return items
    raise ValidationError([Problem(file, "$", "", "expected a JSON object")])


def read_instructions(path: str | Path) -> list[Item]:
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValidationError([Problem(file, "", "", f"cannot read: {exc}")]) from None
    stripped = text.lstrip()
    if stripped.startswith(("{", "[")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValidationError([Problem(file, f"line {exc.lineno}", "", exc.msg)]) from None
        return [Item(i.key, i.text, f"{file}:{i.where}") for i in _from_json(doc, file)]
    first = text.splitlines()[0] if text else ""
    if "\t" in first:
        header = [h.strip().lower() for h in first.split("\t")]
        col = next((c for c in ("language", "instruction", "text") if c in header), None)
        if col is None:
            raise ValidationError(
                [
                    Problem(
                        file, "line 1", "", "TSV header has no 'language' or 'instruction' column"
                    )
                ]
            )
        items = []
        rows = csv.reader(io.StringIO(text), delimiter="\t")
        next(rows)
        for n, values in enumerate(rows, start=2):
            if not any(v.strip() for v in values):
                continue
            row = dict(zip(header, values, strict=False))
            t = (row.get(col) or "").strip()
            if not t:
                raise ValidationError([Problem(file, f"line {n}", col, "empty text")])
            key = "/".join(row[c] for c in ("suite", "bddl_file") if row.get(c)) or f"line{n}"
            items.append(Item(key, t, f"{file}:{n}"))
        return items
    items = []
    for n, line in enumerate(text.splitlines(), start=1):
        t = line.strip()
        if t and not t.startswith("#"):
            items.append(Item(f"{path.name}:{n}", t, f"{file}:{n}"))
    return items


@dataclass
class Removal:
    item: Item
    reason: str  # "exact_train", "near_train", "exact_test", "near_test"
    match: Item
    score: float

    def as_dict(self) -> dict:
        return {
            "key": self.item.key,
            "text": self.item.text,
            "where": self.item.where,
            "reason": self.reason,
            "identical_text": self.item.text == self.match.text,
            "matched_key": self.match.key,
            "matched_text": self.match.text,
            "matched_where": self.match.where,
            "score": round(self.score, 4),
        }


@dataclass
class DedupResult:
    kept: list[Item]
    removed: list[Removal]
    threshold: float

    def report(self) -> dict:
        counts: dict[str, int] = {}
        for r in self.removed:
            counts[r.reason] = counts.get(r.reason, 0) + 1
        return {
            "threshold": self.threshold,
            "normalization": "NFKC, lower case, punctuation to spaces, drop the/a/an/your/please",
            "test_in": len(self.kept) + len(self.removed),
            "kept": len(self.kept),
            "removed": len(self.removed),
            "removed_by_reason": dict(sorted(counts.items())),
            "removals": [r.as_dict() for r in self.removed],
            "kept_items": [{"key": i.key, "text": i.text} for i in self.kept],
        }


def dedup(train: list[Item], test: list[Item], threshold: float = NEAR_THRESHOLD) -> DedupResult:
    """Remove test items that duplicate training items or earlier test items."""
    train_norm: dict[str, Item] = {}
    for it in train:
        train_norm.setdefault(normalize(it.text), it)
    train_list = list(train_norm.items())
    kept: list[Item] = []
    kept_norm: dict[str, Item] = {}
    removed: list[Removal] = []
    for it in test:
        n = normalize(it.text)
        if n in train_norm:
            removed.append(Removal(it, "exact_train", train_norm[n], 1.0))
            continue
        best = _nearest(it, [m for _, m in train_list], threshold)
        if best is not None:
            removed.append(Removal(it, "near_train", best[1], best[0]))
            continue
        if n in kept_norm:
            removed.append(Removal(it, "exact_test", kept_norm[n], 1.0))
            continue
        best = _nearest(it, kept, threshold)
        if best is not None:
            removed.append(Removal(it, "near_test", best[1], best[0]))
            continue
        kept.append(it)
        kept_norm[n] = it
    return DedupResult(kept, removed, threshold)


def _nearest(it: Item, pool: list[Item], threshold: float) -> tuple[float, Item] | None:
    """The most similar near duplicate of ``it`` in ``pool``, or None."""
    best = None
    for m in pool:
        if near_duplicate(it.text, m.text, threshold):
            score = similarity(it.text, m.text)
            if best is None or score > best[0]:
                best = (score, m)
    return best

"""De-duplicate evaluation instructions against training instructions (RDT2 appendix B.5).

Readers (by content, so any file name works), each giving ``(key, text, where)`` items:
- a labels sidecar (JSON with ``schema_version`` and ``steps``): each step's sentence and variants,
  key ``{episode_id}/{step_id}[#rewrite-k|#simplified-k]``; each clip's instruction too;
- an instructions JSON object ``{key: text}`` (``instructions.json``; a list value gives ``key#k``);
- a TSV with a ``language`` (or ``instruction``) column and a header row (the LIBERO fixture), key
  ``{suite}/{bddl_file}`` when those columns exist, else the line number;
- anything else: plain text, one instruction per non-empty line (``#`` starts a comment line).

A test instruction is removed when (in this order) it is an exact duplicate of a training one after
``textsim.normalize``, a near duplicate of one by the matcher (``textsim.Matcher``: the lexical rule,
or the semantic one where the model is installed), or a duplicate (exact or near) of an earlier
*test* instruction. The reason is ``{exact|lexical|semantic}_{train|test}``: which rule matched and
against which set. The report names every removal, its reason, the instruction it matched and the
score; ``explain`` adds, per kept test instruction, its closest non-match that scored within
``margin`` of the threshold or was refused only by the object/action check (a near miss).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

from annotate.textsim import NEAR_THRESHOLD, LexicalMatcher, Matcher, normalize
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
    reason: str  # "{exact|lexical|semantic}_{train|test}"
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


@dataclass(frozen=True)
class NearMiss:
    item: Item
    match: Item
    score: float
    why_not: str

    def as_dict(self) -> dict:
        return {
            "key": self.item.key,
            "text": self.item.text,
            "matched_key": self.match.key,
            "matched_text": self.match.text,
            "score": round(self.score, 4),
            "why_not": self.why_not,
        }


@dataclass
class DedupResult:
    kept: list[Item]
    removed: list[Removal]
    threshold: float
    method: str = "lexical"
    near_misses: list[NearMiss] = field(default_factory=list)
    notice: str | None = None

    def report(self) -> dict:
        counts: dict[str, int] = {}
        for r in self.removed:
            counts[r.reason] = counts.get(r.reason, 0) + 1
        return {
            "method": self.method,
            "notice": self.notice,
            "threshold": self.threshold,
            "normalization": "NFKC, lower case, punctuation to spaces, drop the/a/an/your/please",
            "test_in": len(self.kept) + len(self.removed),
            "kept": len(self.kept),
            "removed": len(self.removed),
            "removed_by_reason": dict(sorted(counts.items())),
            "removals": [r.as_dict() for r in self.removed],
            "kept_items": [{"key": i.key, "text": i.text} for i in self.kept],
            "near_misses": [m.as_dict() for m in self.near_misses],
        }


def dedup(
    train: list[Item],
    test: list[Item],
    threshold: float = NEAR_THRESHOLD,
    matcher: Matcher | None = None,
    within_test: bool = True,
    explain: bool = False,
    margin: float = 0.05,
) -> DedupResult:
    """Remove test items that duplicate training items (or earlier test items, ``within_test``).

    ``matcher`` defaults to the lexical rule at ``threshold``; with ``explain`` the near misses of
    the kept items are listed (score >= matcher threshold - ``margin``)."""
    matcher = matcher or LexicalMatcher(threshold)
    matcher.prepare([it.text for it in (*train, *test)])
    train_norm: dict[str, Item] = {}
    for it in train:
        train_norm.setdefault(normalize(it.text), it)
    train_pool = list(train_norm.values())
    kept: list[Item] = []
    kept_norm: dict[str, Item] = {}
    removed: list[Removal] = []
    misses: list[NearMiss] = []
    floor = matcher.threshold - margin
    for it in test:
        n = normalize(it.text)
        if n in train_norm:
            removed.append(Removal(it, "exact_train", train_norm[n], 1.0))
            continue
        best, miss = _nearest(matcher, it, train_pool, floor)
        if best is not None:
            removed.append(Removal(it, f"{best[2]}_train", best[1], best[0]))
            continue
        if within_test and n in kept_norm:
            removed.append(Removal(it, "exact_test", kept_norm[n], 1.0))
            continue
        if within_test:
            best, miss2 = _nearest(matcher, it, kept, floor)
            if best is not None:
                removed.append(Removal(it, f"{best[2]}_test", best[1], best[0]))
                continue
            if miss2 is not None and (miss is None or miss2.score > miss.score):
                miss = miss2
        if explain and miss is not None:
            misses.append(miss)
        kept.append(it)
        kept_norm[n] = it
    return DedupResult(kept, removed, matcher.threshold, matcher.name, misses)


def _nearest(
    matcher: Matcher, it: Item, pool: list[Item], floor: float
) -> tuple[tuple[float, Item, str] | None, NearMiss | None]:
    """(the best near duplicate of ``it`` in ``pool`` as (score, item, method), or None;
    the best non-match scoring >= ``floor``, or None)."""
    best: tuple[float, Item, str] | None = None
    miss: NearMiss | None = None
    for m in pool:
        r = matcher.match(it.text, m.text)
        if r.near:
            if best is None or r.score > best[0]:
                best = (r.score, m, r.method)
        elif r.score >= floor and (miss is None or r.score > miss.score):
            miss = NearMiss(it, m, r.score, r.why_not)
    return best, miss

"""When two instructions count as the same: one normalisation and one similarity, for augment and dedup.

- ``normalize(text)``: Unicode NFKC, lower case, every character that is not a letter, digit or
  space becomes a space, the filler words ``FILLERS`` (articles, "your", "please") are dropped and
  spaces collapsed. Two texts with the same normal form are *exact duplicates*
  ("Pick up the red cup." == "pick up red cup").
- ``similarity(a, b)``: ``difflib.SequenceMatcher`` ratio (``2 M / T``) over the word sequences of
  the normal forms, in [0, 1]. It is order-sensitive on purpose: "With the right hand, pick up the
  cup" is a real rewrite of "Pick up the cup with the right hand" (0.5), while "Pick up the red cup
  now" is a near copy of "Pick up the red cup" (0.89).
- ``near_duplicate(a, b, threshold)``: similarity >= ``threshold`` (``NEAR_THRESHOLD`` = 0.85) *and*
  the word sequences differ only by words added or dropped, never by a word replaced by another.
  Added qualifiers ("carefully", "now", "the wine rack" for "the rack") make near copies; a swapped
  word changes the meaning as often as not ("left" vs "right compartment", "red" vs "white mug",
  "with" vs "using the right hand") and so does not.

Two matchers behind one interface (:class:`Matcher`: ``prepare(texts)``, ``match(a, b) -> Match``):

- :class:`LexicalMatcher`: ``near_duplicate`` above; needs nothing installed (the fallback).
- :class:`SemanticMatcher`: same meaning with the same object and action. The action classes,
  attribute, object and hand words of both sentences must agree (``annotate.frames.agree``: a
  verb-synonym table and the object words in order, so "open"/"close the drawer" or "the red"/"the
  blue block" never match; what the tables lack, verbs outside them, one noun for another and
  compounds, is compared by the model's word and phrase embeddings, ``annotate.senses``, behind
  an explicit list of opposites), and then either the lexical rule holds or the cosine similarity
  of their all-MiniLM-L6-v2 embeddings (``annotate.embed``, extra ``umi-pipeline[semantic]``) is at
  least ``SEMANTIC_THRESHOLD``.

``SEMANTIC_THRESHOLD`` = 0.70 was chosen on the labelled set ``tests/data/instruction_paraphrases.tsv``
(the 113 distinct LIBERO instructions of ``../shared/fixtures/instructions`` grouped by task, plus
174 paraphrases written for it: 287 texts, 118 tasks; pairs within a task are near duplicates, pairs
across tasks are not), as the highest threshold with recall >= 0.99 (the object/action check keeps
precision at 1.0 for any threshold from 0.5 up; a high threshold keeps a say for the embedding where
that check errs). There, on all 41,041 pairs (309 same-task): precision 1.000, recall 0.997, 0 pairs
of different tasks matched (recall about 0.97 at 0.75, 0.91 at 0.80, 0.86 at 0.85). The lexical
rule on the same pairs: recall 0.026.
The verb table and object rules were written with that set in view, so it flatters them. The first
held-out set (``instruction_paraphrases_heldout.tsv``, 107 same-task pairs) scored 0.729 recall with
the tables alone and was then examined while the word-similarity rules of ``annotate.senses`` were
made (1.000 / 1.000 now: examined, not held out). The second
(``instruction_paraphrases_heldout2.tsv``: 227 crowd-style paraphrases and 40 hard negatives,
written before those rules, scored once) is the held-out figure: precision 0.953, recall 0.797, 33
merges across tasks at its one scoring (842 same-task pairs of 119,616); with two of its labels
corrected after that (its header says which) 0.962 / 0.798 / 27 (848 pairs), where the tables alone,
without annotate.senses, give 0.967 / 0.748 / 22 (the 5 more merges: the compound rule, 3, and "the
stove top" read as the stove, 2). Both are under the targets (recall >= 0.9 at precision >= 0.95, 0
merges). What it found: merges through count words ("the pair of moka pots" = "the moka pot"), "in"
against "on top of" the cabinet (prepositions are not compared), a word dropped that names another
object ("the white mug to the front of the yellow and white mug" reversed), a word outside the
position list ("the lowest drawer" = "the drawer"), the compound rule for "X of Y" ("the shelf of
the cabinet" = "the cabinet"), and two labels of the set itself (6 merges, corrected); misses
through framing words ("for me", "go ahead and"), nouns the model puts apart ("section" /
"compartment" 0.43, "coffee pot" / "moka pot"), "on" read as a state particle in "press on the
button", short sentences under 0.70 ("light the burner"), and two verbs both outside the table
("tap" / "hit").
``benchmarks/annotate.py --language-only`` prints all of these.
"""

from __future__ import annotations

import difflib
import re
import unicodedata
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from annotate.embed import Embedder
    from annotate.frames import Frame

__all__ = [
    "FILLERS",
    "NEAR_THRESHOLD",
    "SEMANTIC_THRESHOLD",
    "normalize",
    "similarity",
    "near_duplicate",
    "tokens",
    "Match",
    "Matcher",
    "LexicalMatcher",
    "SemanticMatcher",
    "get_matcher",
]

FILLERS = frozenset({"the", "a", "an", "your", "please"})
NEAR_THRESHOLD = 0.85
SEMANTIC_THRESHOLD = 0.70
_NON_WORD = re.compile(r"[^\w\s]|_", re.UNICODE)


def tokens(text: str) -> list[str]:
    text = unicodedata.normalize("NFKC", text).lower()
    return [w for w in _NON_WORD.sub(" ", text).split() if w not in FILLERS]


def normalize(text: str) -> str:
    return " ".join(tokens(text))


def similarity(a: str, b: str) -> float:
    ta, tb = tokens(a), tokens(b)
    if not ta and not tb:
        return 1.0
    return difflib.SequenceMatcher(None, ta, tb, autojunk=False).ratio()


def near_duplicate(a: str, b: str, threshold: float = NEAR_THRESHOLD) -> bool:
    ta, tb = tokens(a), tokens(b)
    sm = difflib.SequenceMatcher(None, ta, tb, autojunk=False)
    if sm.ratio() < threshold:
        return False
    return all(op != "replace" for op, *_ in sm.get_opcodes())


@dataclass(frozen=True)
class Match:
    """``near``: a near duplicate; ``method``: "lexical" or "semantic" (which rule said so);
    ``score``: that rule's similarity (for a non-match, the semantic one where there is a model);
    ``why_not``: for a non-match, the reason."""

    near: bool
    score: float
    method: str
    why_not: str = ""


class Matcher(Protocol):
    name: str
    threshold: float

    def prepare(self, texts: Iterable[str]) -> None: ...

    def match(self, a: str, b: str) -> Match: ...


class LexicalMatcher:
    """The word-sequence rule (``near_duplicate``)."""

    name = "lexical"

    def __init__(self, threshold: float = NEAR_THRESHOLD) -> None:
        self.threshold = threshold

    def prepare(self, texts: Iterable[str]) -> None:
        return None

    def match(self, a: str, b: str) -> Match:
        score = similarity(a, b)
        if near_duplicate(a, b, self.threshold):
            return Match(True, score, "lexical")
        why = "a word replaced" if score >= self.threshold else f"{score:.3f} < {self.threshold}"
        return Match(False, score, "", why)


class SemanticMatcher:
    """Embedding similarity gated by the object/action check (module docstring)."""

    name = "semantic"

    def __init__(
        self,
        embedder: Embedder,
        threshold: float = SEMANTIC_THRESHOLD,
        lexical_threshold: float = NEAR_THRESHOLD,
    ) -> None:
        from annotate.frames import frame
        from annotate.senses import EmbeddingSense

        self.embedder = embedder
        self.sense = EmbeddingSense(embedder)
        self.threshold = threshold
        self.lexical_threshold = lexical_threshold
        self._frame = frame
        self._frames: dict[str, Frame] = {}

    def _frame_of(self, text: str) -> Frame:
        f = self._frames.get(text)
        if f is None:
            f = self._frames[text] = self._frame(text)
        return f

    def prepare(self, texts: Iterable[str]) -> None:
        self.embedder.encode(list(dict.fromkeys(texts)))

    def cosine(self, a: str, b: str) -> float:
        return self.embedder.cosine(a, b)

    def match(self, a: str, b: str) -> Match:
        from annotate.frames import agree

        fa, fb = self._frame_of(a), self._frame_of(b)
        cos = self.cosine(a, b)
        ok, why = agree(fa, fb, self.sense)
        if not ok:
            return Match(False, cos, "", why)
        if near_duplicate(a, b, self.lexical_threshold):
            return Match(True, similarity(a, b), "lexical")
        if cos >= self.threshold:
            return Match(True, cos, "semantic")
        return Match(False, cos, "", f"embedding similarity {cos:.3f} < {self.threshold}")


def get_matcher(
    method: str = "auto",
    threshold: float | None = None,
    lexical_threshold: float = NEAR_THRESHOLD,
) -> tuple[Matcher, str | None]:
    """(matcher, notice): ``method`` "lexical", "semantic" (the model must be installed) or "auto"
    (semantic where the model is installed, else lexical with a notice naming the extra)."""
    from annotate.embed import SemanticUnavailable, load_embedder

    if method not in ("auto", "lexical", "semantic"):
        raise ValueError(f"unknown method {method!r} (auto, lexical or semantic)")
    if method == "lexical":
        return LexicalMatcher(threshold if threshold is not None else lexical_threshold), None
    try:
        emb = load_embedder()
    except SemanticUnavailable as exc:
        if method == "semantic":
            raise
        return LexicalMatcher(lexical_threshold), f"lexical rule only: {exc}"
    t = threshold if threshold is not None else SEMANTIC_THRESHOLD
    return SemanticMatcher(emb, t, lexical_threshold), None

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
  attribute, object and hand words of both sentences must agree (``annotate.agreement.agree``: a
  verb-synonym table and the object words in order, so "open"/"close the drawer" or "the red"/"the
  blue block" never match; what the tables lack, verbs outside them, one noun for another and
  compounds, is compared by the model's word and phrase embeddings, ``annotate.senses``, behind
  an explicit list of opposites), and then either the lexical rule holds or the cosine similarity
  of their all-MiniLM-L6-v2 embeddings (``annotate.embed``, extra ``umi-pipeline[semantic]``) is at
  least ``SEMANTIC_THRESHOLD``.

Where the tables alone make the two sentences agree (no verb outside them, no noun compared by
the model) the embedding gate is ``FRAME_THRESHOLD`` = 0.50, elsewhere ``SEMANTIC_THRESHOLD`` = 0.70:
the frame is then a canonical form of both, and the embedding's cosine mostly measures wording
("light the burner" / "switch on the stove" 0.60), so a low gate keeps a say for it only where the
frame is blind. Both were chosen on the labelled set ``tests/data/instruction_paraphrases.tsv``
(the 113 distinct LIBERO instructions of ``../shared/fixtures/instructions`` grouped by task, plus
174 paraphrases written for it: 287 texts, 118 tasks; pairs within a task are near duplicates, pairs
across tasks are not) and the first two held-out sets: ``SEMANTIC_THRESHOLD`` as the highest with
recall >= 0.99 on the labelled set (recall about 0.97 at 0.75, 0.91 at 0.80, 0.86 at 0.85);
``FRAME_THRESHOLD`` swept from 0.7 down to 0.3 with no merge at any (second held-out set recall
0.920 at 0.7, 0.947 at 0.6, 0.953 at 0.5, 0.954 at 0.4 and 0.3). On the labelled set's 41,041 pairs
(309 same-task): precision 1.000, recall 1.000, 0 merges; the lexical rule: recall 0.026.

Five held-out sets, each scored once before it was examined while the rules were reworked,
except the last, which is the held-out figure. Sets 1 and 2 were written before the rules made for
them; sets 3 to 5 blind, by someone who read only the LIBERO instructions (never this code nor the
failures of the sets before). Precision / recall / merges across tasks at each set's one scoring,
then with the rules of today ("negatives" are hard negatives, a group each):

- ``instruction_paraphrases_heldout.tsv`` (107 same-task pairs): 0.729 recall with the tables alone
  at its scoring; 1.000 / 1.000 / 0 today.
- ``..._heldout2.tsv`` (227 paraphrases, 40 negatives): 0.953 / 0.797 / 33 (0.962 / 0.798 / 27 with
  two labels corrected); today 1.000 / 0.959 / 0.
- ``..._heldout3.tsv`` (224 paraphrases, 54 negatives): 0.948 / 0.808 / 44 (the code before it:
  0.924 / 0.693 / 56); today 1.000 / 0.943 / 0.
- ``..._heldout4.tsv`` (247 paraphrases, 56 negatives, four writing styles): 0.985 / 0.871 / 21 (the
  code before the third set's rework: 0.906 / 0.643 / 103); today 1.000 / 0.908 / 0.
- ``..._heldout5.tsv`` (282 paraphrases, 58 negatives), the held-out figure: precision 1.000,
  recall 0.917, 0 merges across tasks over 2,307 same-task pairs of 361,382 (the code before the
  third set's rework: 0.926 / 0.649 / 119). At its scoring it merged 6 pairs, all between its
  negative "Close the middle layer of the drawer" and the earlier sets' negative "close the middle
  drawer of the cabinet", which mean the same; its header joins them, nothing else changed. Two
  earlier sets' negatives were joined in the same way (their headers say which).

What the reworks added, each for a failure of a set before: possessives read as "of" ("the
cabinet's top drawer"), count words with "of" ("both of the moka pots"), "-most" and "lowest"
positions, "on (the) top of" and "in" kept apart for what has an inside (a cabinet, a drawer) and
for shelves, a side or position before "of" as a place ("to the right of the plate" is not "the
right plate", "the top of the cabinet" not its top layer), attributes compared per object, each
object's verb ("close the bottom drawer and open the top one" is not the other way round),
"stack" as placing, particles before "of" as prepositions ("pull the block out of the drawer"),
"press on" as pressing, "the right one" / "the one on the left" resolved to an earlier object, a
repeated object ("and close the drawer") read as "it", objects joined by "and" in any order, a
terse placement without a verb ("bowl on stove"), framing words ("go ahead and", "for me"). What
the held-out set still misses (0.083 of its pairs): nouns the model puts apart ("section" /
"compartment", "layer" / "drawer", "drawer" / "cabinet" of one scene), "slide it under" read as
pushing, wrappers ("the bottle of salad dressing"), "I'd like you to", two clauses swapped, a count
on one side only ("put both bowls in the tray"), and "get the stove going".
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
    "FRAME_THRESHOLD",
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
FRAME_THRESHOLD = 0.50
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
        frame_threshold: float | None = None,
    ) -> None:
        from annotate.frames import frame
        from annotate.senses import EmbeddingSense

        self.embedder = embedder
        self.sense = EmbeddingSense(embedder)
        self.threshold = threshold
        self.lexical_threshold = lexical_threshold
        self.frame_threshold = FRAME_THRESHOLD if frame_threshold is None else frame_threshold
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
        from annotate.agreement import agree

        fa, fb = self._frame_of(a), self._frame_of(b)
        cos = self.cosine(a, b)
        by_tables = agree(fa, fb)[0]
        ok, why = (True, "") if by_tables else agree(fa, fb, self.sense)
        if not ok:
            return Match(False, cos, "", why)
        if near_duplicate(a, b, self.lexical_threshold):
            return Match(True, similarity(a, b), "lexical")
        level = self.frame_threshold if by_tables else self.threshold
        if cos >= level:
            return Match(True, cos, "semantic")
        return Match(False, cos, "", f"embedding similarity {cos:.3f} < {level}")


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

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
"""

from __future__ import annotations

import difflib
import re
import unicodedata

__all__ = ["FILLERS", "NEAR_THRESHOLD", "normalize", "similarity", "near_duplicate", "tokens"]

FILLERS = frozenset({"the", "a", "an", "your", "please"})
NEAR_THRESHOLD = 0.85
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

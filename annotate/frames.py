"""What an instruction does to what: its actions, its object words and its hand, for agreement checks.

Embedding similarity alone cannot tell "open the drawer" from "close the drawer" (cosine 0.91 with
all-MiniLM-L6-v2) or the red block from the blue one. :func:`frame` reads a sentence into

- ``actions``: the set of action classes of its verbs (``ACTIONS``: synonyms map to one class,
  phrasal verbs by their particle, "turn the stove on" = "switch on the stove" = ``turn_on``; "pick X
  and place it" counts as ``put`` alone, since putting implies taking);
- ``keys``: its object and location words in order, each by its class (``NOUN_SYNONYMS``: "mug" =
  "cup"; plurals singular), with attribute words (colours, sides, positions, "under", "between")
  marked as such;
- ``hand``: "left" / "right" / "both" when a hand, gripper or arm is named.

:func:`agree` says whether two frames may be the same instruction: the same action classes, the
same attribute words, hands that do not contradict, and object words of which one sequence is a
subsequence of the other (words may be dropped, "the bottom drawer of the cabinet" = "the bottom
drawer", never replaced or reordered: "stack the left bowl on the right bowl" is not "stack the
right bowl on the left bowl"). :func:`same_content` is stricter (object words equal) and
:func:`simplifies` allows attributes and the hand to be dropped, for augmentation.
"""

from __future__ import annotations

import re
import unicodedata
from dataclasses import dataclass

__all__ = ["ACTIONS", "NOUN_SYNONYMS", "Frame", "frame", "agree", "same_content", "simplifies"]

# Action classes: single verbs, and verb + particle (the particle within 4 words after the verb).
ACTIONS: dict[str, str] = {
    **dict.fromkeys(
        "pick take grab grasp grip seize lift raise get fetch hold hoist collect remove retrieve"
        " snatch".split(),
        "take",
    ),
    **dict.fromkeys(
        "put place set lay move carry transport shift bring transfer drop deposit position insert"
        " load relocate return stick leave rest".split(),
        "put",
    ),
    **dict.fromkeys("stack pile".split(), "stack"),
    **dict.fromkeys("push press nudge shove depress slide".split(), "push"),
    **dict.fromkeys("open".split(), "open"),
    **dict.fromkeys("close shut".split(), "close"),
    **dict.fromkeys("reach approach".split(), "reach"),
    **dict.fromkeys("release".split(), "release"),
    **dict.fromkeys("wipe scrub clean".split(), "wipe"),
    **dict.fromkeys("shake jiggle".split(), "shake"),
    **dict.fromkeys("pour tip".split(), "pour"),
    **dict.fromkeys("fold".split(), "fold"),
    **dict.fromkeys("ignite light".split(), "turn_on"),
    **dict.fromkeys("extinguish".split(), "turn_off"),
    **dict.fromkeys("manipulate handle".split(), "other"),
}
# verb -> {particle: class}; the particle overrides the verb's own class.
_PARTICLES: dict[str, dict[str, str]] = {
    "turn": {"on": "turn_on", "off": "turn_off"},
    "switch": {"on": "turn_on", "off": "turn_off"},
    "power": {"on": "turn_on", "off": "turn_off"},
    "pull": {"open": "open", "out": "open", "shut": "close", "closed": "close"},
    "slide": {"open": "open", "shut": "close", "closed": "close"},
    "push": {"shut": "close", "closed": "close", "open": "open"},
    "swing": {"open": "open", "shut": "close", "closed": "close"},
    "let": {"go": "release"},
}
_PARTICLE_WORDS = {p for d in _PARTICLES.values() for p in d}
NOUN_SYNONYMS: dict[str, str] = {
    "mug": "cup",
    "dish": "plate",
    "cube": "block",
    "bin": "basket",
    "cooktop": "stove",
    "burner": "stove",
    "stovetop": "stove",
    "cupboard": "cabinet",
    "skillet": "pan",
    "sauce": "sauce",
    "ketchup": "ketchup",
    "shelves": "shelf",
    "bbq": "barbecue",
    "knives": "knife",
}
_COLOURS = set(
    "red blue green yellow white black orange purple pink brown gray grey silver golden".split()
)
_SIDES = {"left": "left", "right": "right", "leftmost": "left", "rightmost": "right"}
_POSITIONS = {
    "top": "top",
    "upper": "top",
    "bottom": "bottom",
    "lower": "bottom",
    "middle": "middle",
    "center": "middle",
    "centre": "middle",
    "central": "middle",
    "front": "front",
    "back": "back",
    "rear": "back",
}
_RELATIONS = {
    "under": "under",
    "underneath": "under",
    "beneath": "under",
    "below": "under",
    "between": "between",
    "next": "next",
    "beside": "next",
    "near": "next",
    "by": "next",
}
# Words that end a noun phrase: conjunctions and prepositions ("of" does not: it joins a head noun
# to its complement, "the top drawer of the cabinet").
_BOUNDARY = set(
    """and then or in into inside within on onto upon atop to toward towards from at with using via
    over out off up down for around across through along""".split()
) | set(_RELATIONS)
# Words that only wrap an object: "the cream cheese box" = "the cream cheese", "the microwave door"
# = "the microwave", "the right side of the plate" = "the right of the plate".
_WRAPPERS = set("box carton door layer side package packet can jar container".split())
_COUNTS = {"both": "2", "two": "2", "three": "3", "pair": "2"}
_HAND_NOUNS = {"hand", "hands", "gripper", "grippers", "arm", "arms"}
# Words that carry neither action nor object: articles, pronouns, plain prepositions, adverbs,
# politeness, and verbs that only frame an instruction ("go and", "try to", "use X to").
_IGNORE = (
    set(
        """a an the your my its it them they their this that these those one ones and then or also
    both to of on onto in into inside within at from off out up down over by with using via for
    onto upon atop toward towards near next beside besides by around across through along
    is are be which located sitting lying resting found currently there here
    please now carefully gently slowly quickly just simply go try use make sure kindly robot
    can could would you should will let have need want must
    again first finally afterwards after before once so""".split()
    )
    - _BOUNDARY
    - {"both"}
)
_WORD = re.compile(r"[^\w\s]|_", re.UNICODE)


@dataclass(frozen=True)
class Frame:
    actions: frozenset[str]
    keys: tuple[str, ...]  # object words in order; attributes as "@word"
    hand: str | None
    # (object and attribute words, head noun) per noun phrase, in order
    phrases: tuple[tuple[frozenset[str], str | None], ...] = ()

    @property
    def attributes(self) -> tuple[str, ...]:
        return tuple(sorted(k for k in self.keys if k.startswith("@")))

    @property
    def nouns(self) -> tuple[str, ...]:
        return tuple(k for k in self.keys if not k.startswith("@"))


def _singular(w: str) -> str:
    if w in NOUN_SYNONYMS:
        return NOUN_SYNONYMS[w]
    if len(w) > 3 and w.endswith("ies"):
        w = w[:-3] + "y"
    elif len(w) > 3 and w.endswith(("ches", "shes", "xes", "sses")):
        w = w[:-2]
    elif len(w) > 3 and w.endswith("s") and not w.endswith(("ss", "us", "is")):
        w = w[:-1]
    return NOUN_SYNONYMS.get(w, w)


def _words(text: str) -> list[str]:
    text = unicodedata.normalize("NFKC", text).lower().replace("'s", " ")
    return _WORD.sub(" ", text).split()


def frame(text: str) -> Frame:
    words = _words(text)
    actions: list[str] = []
    hand: str | None = None
    skip: set[int] = set()
    # Hand phrases first: "(the) left|right|both hand(s)/gripper(s)/arm(s)".
    for i, w in enumerate(words):
        if w in _HAND_NOUNS:
            prev = words[i - 1] if i else ""
            if prev in ("left", "right", "both"):
                hand = prev
                skip |= {i - 1, i}
            else:
                skip.add(i)
    # "on top of X" is "on X".
    for i in range(len(words) - 2):
        if words[i] in ("on", "onto", "at") and words[i + 1] == "top" and words[i + 2] == "of":
            skip.add(i + 1)
    # Phrasal verbs: a verb with a particle within the next four words.
    for i, w in enumerate(words):
        if i in skip:
            continue
        if w in _PARTICLES:
            for j in range(i + 1, min(len(words), i + 8)):
                if words[j] in ("and", "then"):
                    break
                if words[j] in _PARTICLES[w] and j not in skip:
                    actions.append(_PARTICLES[w][words[j]])
                    skip |= {i, j}
                    break
            else:
                if w in ACTIONS:
                    actions.append(ACTIONS[w])
                skip.add(i)
            continue
        if (
            w in ACTIONS
            and w not in ("open", "close")
            or (w in ("open", "close") and _is_verb_position(words, i))
        ):
            actions.append(ACTIONS[w])
            skip.add(i)
    verbs = {i for i in skip if words[i] in ACTIONS or words[i] in _PARTICLES}
    phrases: list[tuple[list[str], list[str], str | None]] = []  # (nouns, attributes, head)
    nouns: list[str] = []
    attrs: list[str] = []
    head: str | None = None

    def close_phrase() -> None:
        nonlocal nouns, attrs, head
        if nouns or attrs:
            phrases.append((nouns, attrs, head or (nouns[-1] if nouns else None)))
        nouns, attrs, head = [], [], None

    for i, w in enumerate(words):
        if i in verbs or w in _BOUNDARY:
            close_phrase()
            if w in _RELATIONS:
                attrs.append("@" + _RELATIONS[w])
            continue
        if w == "of" and nouns and head is None:
            head = nouns[-1]
            continue
        if i in skip or w in _IGNORE or w in _WRAPPERS or w in ("open", "close", "shut", "closed"):
            continue  # "open" here is an adjective ("the open drawer")
        if w in _COLOURS:
            attrs.append("@" + w)
        elif w in _SIDES:
            attrs.append("@" + _SIDES[w])
        elif w in _POSITIONS:
            attrs.append("@" + _POSITIONS[w])
        elif w in _COUNTS and i + 1 < len(words) and words[i + 1] not in _IGNORE:
            attrs.append("@" + _COUNTS[w])
        elif w.isdigit():
            attrs.append("@" + w)
        elif w not in _COUNTS:
            nouns.append(_singular(w))
    close_phrase()
    # A phrase of attributes only ("on the left") belongs to the phrase before it.
    merged: list[tuple[list[str], list[str], str | None]] = []
    for ns, ats, hd in phrases:
        if not ns and merged:
            merged[-1][1].extend(ats)
        elif merged and not merged[-1][0]:
            merged[-1] = (ns, merged[-1][1] + ats, hd)
        else:
            merged.append((list(ns), list(ats), hd))
    acts = set(actions)
    if "put" in acts or "stack" in acts:
        acts.discard("take")
    return Frame(
        frozenset(acts),
        tuple(k for ns, ats, _ in merged for k in (*ats, *ns)),
        hand,
        tuple((frozenset([*ns, *ats]), hd) for ns, ats, hd in merged),
    )


def _is_verb_position(words: list[str], i: int) -> bool:
    """'open'/'close' as a verb: not right after an article ("the open drawer")."""
    return not (i and words[i - 1] in ("the", "a", "an", "is", "are", "be"))


def _hands_agree(a: Frame, b: Frame) -> bool:
    return a.hand is None or b.hand is None or a.hand == b.hand


def agree(a: Frame, b: Frame) -> tuple[bool, str]:
    """(may be the same instruction, why not): for de-duplication."""
    if a.actions != b.actions:
        return False, f"actions differ ({', '.join(sorted(a.actions)) or 'none'} vs " + (
            f"{', '.join(sorted(b.actions)) or 'none'})"
        )
    if a.attributes != b.attributes:
        return False, (
            f"attributes differ ({' '.join(a.attributes) or 'none'} vs "
            f"{' '.join(b.attributes) or 'none'})"
        )
    if not _hands_agree(a, b):
        return False, f"hands differ ({a.hand} vs {b.hand})"
    diff = f"objects differ ({' '.join(a.nouns) or 'none'} vs {' '.join(b.nouns) or 'none'})"
    if len(a.phrases) != len(b.phrases):
        return False, diff
    for (na, ha), (nb, hb) in zip(a.phrases, b.phrases, strict=True):
        if ha != hb or not (na <= nb or nb <= na):
            return False, diff
    return True, ""


def same_content(original: Frame, variant: Frame) -> tuple[bool, str]:
    """A rewrite: the same actions, object words (any order) and hand as the original."""
    if original.actions != variant.actions:
        return False, "action changed"
    if sorted(original.keys) != sorted(variant.keys):
        return False, "object changed"
    if original.hand != variant.hand:
        return False, "hand changed"
    return True, ""


def simplifies(original: Frame, variant: Frame) -> tuple[bool, str]:
    """A simplified variant: the same actions and object head; attributes or the hand may go."""
    if original.actions != variant.actions:
        return False, "action changed"
    if variant.hand is not None and variant.hand != original.hand:
        return False, "hand changed"
    if not set(variant.keys) <= set(original.keys):
        return False, "object changed"
    if original.nouns and (not variant.nouns or variant.nouns[-1] != original.nouns[-1]):
        return False, "object dropped"
    return True, ""

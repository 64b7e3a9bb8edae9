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
right bowl on the left bowl"). With a :class:`Sense` (``annotate.senses``, the embedding model),
``agree`` also places what the tables lack: a verb outside ``ACTIONS`` (kept as "?verb") may stand
for an action class of the other sentence, unless an explicit guard rules it out
(``OPPOSITE_ACTIONS``; a particle: "shut off" is never "turn_on"; a goal or source preposition:
"toss it into" is no "take"; a negating prefix: "unfold"); one noun may stand for another, and a compound
for a shorter name ("the microwave oven" / "the microwave"). State particles give a class with any
verb outside put/take ("shut off the stove", "flip the stove on"); a position word after its noun
is a part of it ("the stove top"). :func:`same_content` is stricter (object words equal) and
:func:`simplifies` allows attributes and the hand to be dropped, for augmentation.
"""

from __future__ import annotations

import itertools
import re
import unicodedata
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

__all__ = [
    "ACTIONS",
    "NOUN_SYNONYMS",
    "OPPOSITE_ACTIONS",
    "Frame",
    "Phrase",
    "Verb",
    "Sense",
    "frame",
    "agree",
    "same_content",
    "simplifies",
]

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
# Particles and resultatives that name the state an action leaves behind, with any verb outside
# the put/take classes (there "on"/"off" are prepositions: "take the pot off the stove"): "shut off
# the stove", "flip the stove on", "kick the drawer shut".
_STATE_PARTICLES = {
    "on": "turn_on",
    "off": "turn_off",
    "open": "open",
    "shut": "close",
    "closed": "close",
}
# Particles of a verb outside the table ("fire up the stove"): part of the verb. Not "in", "out",
# "over": before a noun phrase they are prepositions as often ("the butter in the basket").
_VERB_PARTICLES = {"up", "down", "away"}
# The small explicit list of opposites the embedding cannot tell apart (it puts "open" and "close
# the drawer" at 0.91): an action class and its opposite, and what a particle rules out.
OPPOSITE_ACTIONS = {
    "turn_on": "turn_off",
    "turn_off": "turn_on",
    "open": "close",
    "close": "open",
    "take": "put",
    "put": "take",
}
_PARTICLE_RULES_OUT = {
    "on": {"turn_off", "close"},
    "up": {"turn_off", "close", "put"},
    "off": {"turn_on", "open"},
    "down": {"take", "turn_on"},
    "out": {"close", "put"},
    "in": {"take", "open"},
    "open": {"close"},
    "shut": {"open"},
    "closed": {"open"},
}
_NEGATING_PREFIXES = ("un", "dis")
# Where the object goes after a verb outside the table: a goal makes it a placement ("toss it into
# the basket"), a source a removal ("yank it out of the drawer").
_GOALS = {"into", "onto", "in", "on", "inside", "to", "toward", "towards", "atop", "upon"}
_SOURCES = {"from", "off", "out"}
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
_DETERMINERS = set(
    "the a an your my its it them this that these those their each every all".split()
)
# Words that may come before an imperative's verb ("please go", "could you", "then").
_FRAMING = _IGNORE - _DETERMINERS
_NOT_VERBS = (
    (_IGNORE | _DETERMINERS | _BOUNDARY | _COLOURS | set(_SIDES) | set(_POSITIONS) | set(_COUNTS))
    | _HAND_NOUNS
    | _WRAPPERS
)
_WORD = re.compile(r"[^\w\s]|_", re.UNICODE)


@dataclass(frozen=True)
class Phrase:
    words: frozenset[str]  # object and attribute words
    head: str | None
    nouns: tuple[str, ...]  # object words in order


@dataclass(frozen=True)
class Verb:
    """A verb outside ``ACTIONS``: its words ("hit", "fire up") and their positions in ``words``."""

    text: str
    at: tuple[int, ...]


@dataclass(frozen=True)
class Frame:
    actions: frozenset[str]  # action classes; a verb outside the table as "?verb"
    keys: tuple[str, ...]  # object words in order; attributes as "@word"
    hand: str | None
    phrases: tuple[Phrase, ...] = ()
    words: tuple[str, ...] = ()  # the sentence as read (lower case, no punctuation)
    classes: tuple[str, ...] = ()  # action classes in order, before "take" folds into "put"
    unknown: tuple[Verb, ...] = ()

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
            sp = _state_particle(words, i, skip) if ACTIONS[w] not in ("take", "put") else None
            actions.append(_STATE_PARTICLES[words[sp]] if sp is not None else ACTIONS[w])
            skip |= {i} if sp is None else {i, sp}
    unknown = _unknown_verbs(words, skip, actions)
    verbs = {i for i in skip if words[i] in ACTIONS or words[i] in _PARTICLES}
    verbs |= {i for v in unknown for i in v.at}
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
        elif w in _POSITIONS and nouns and _ends_phrase(words, i, verbs):
            nouns.append(w)  # a part after its whole: "the stove top", "the cabinet top"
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
    return Frame(
        _fold(actions),
        tuple(k for ns, ats, _ in merged for k in (*ats, *ns)),
        hand,
        tuple(Phrase(frozenset([*ns, *ats]), hd, tuple(ns)) for ns, ats, hd in merged),
        tuple(words),
        tuple(actions),
        unknown,
    )


def _fold(classes: Iterable[str]) -> frozenset[str]:
    acts = set(classes)
    if "put" in acts or "stack" in acts:
        acts.discard("take")
    return frozenset(acts)


def _state_particle(words: list[str], i: int, skip: set[int]) -> int | None:
    """The index of a state particle right after the verb at ``i`` or ending its clause."""
    end = i + 1
    while end < len(words) and words[end] not in ("and", "then"):
        end += 1
    for j in (i + 1, end - 1):
        if i < j < len(words) and j not in skip and words[j] in _STATE_PARTICLES:
            return j
    return None


def _unknown_verbs(words: list[str], skip: set[int], actions: list[str]) -> tuple[Verb, ...]:
    """Verbs outside the table: the first word of a clause (after "please", "could you", "and",
    "then", "to") that is no known word and takes an object ("hit the button", "toss it") or a
    particle ("fire up the stove"). A state particle gives the class at once ("flip on the light");
    otherwise the verb is kept as "?verb" for the embedding to place (``agree``)."""
    found: list[Verb] = []
    starts = [0] + [i + 1 for i, w in enumerate(words) if w in ("and", "then", "to")]
    for i in starts:
        while i < len(words) and words[i] in _FRAMING:
            i += 1
        if i + 1 >= len(words) or i in skip:
            continue
        w, nxt = words[i], words[i + 1]
        if w in _NOT_VERBS or w in ACTIONS or w in _PARTICLES or w.isdigit() or i + 1 in skip:
            continue
        j = _state_particle(words, i, skip)
        if j is not None:
            actions.append(_STATE_PARTICLES[words[j]])
            skip |= {i, j}
        elif nxt in _VERB_PARTICLES and (i + 2 == len(words) or words[i + 2] in _DETERMINERS):
            found.append(Verb(f"{w} {nxt}", (i, i + 1)))
        elif nxt in _DETERMINERS:
            found.append(Verb(w, (i,)))
        else:
            continue
        skip.add(i)
    for v in found:
        actions.append("?" + v.text)
        skip.update(v.at)
    return tuple(found)


def _ends_phrase(words: list[str], i: int, verbs: set[int]) -> bool:
    return i + 1 == len(words) or words[i + 1] in _BOUNDARY or i + 1 in verbs


def _is_verb_position(words: list[str], i: int) -> bool:
    """'open'/'close' as a verb: not right after an article ("the open drawer")."""
    return not (i and words[i - 1] in ("the", "a", "an", "is", "are", "be"))


def _hands_agree(a: Frame, b: Frame) -> bool:
    return a.hand is None or b.hand is None or a.hand == b.hand


class Sense(Protocol):
    """Word and phrase similarity for what the tables do not list (``annotate.senses``)."""

    def verb_fits(self, f: Frame, verb: Verb, action: str, versus_opposite: bool) -> bool:
        """``verb`` may stand for ``action`` in ``f`` (and, with ``versus_opposite``, not for the
        opposite class: False where a guard has ruled the opposite out already)."""
        ...

    def same_noun(self, a: str, b: str) -> bool: ...

    def same_phrase(self, short: tuple[str, ...], long: tuple[str, ...]) -> bool: ...


def action_forms(action: str) -> list[str]:
    """Every verb of the tables for an action class ("turn_on": "ignite", "turn on", ...)."""
    forms = [w for w, c in ACTIONS.items() if c == action]
    forms += [f"{v} {p}" for v, d in _PARTICLES.items() for p, c in d.items() if c == action]
    return forms


def _ruled_out(f: Frame, verb: Verb) -> set[str]:
    """The explicit guards: the classes a particle rules out ("shut off" is never "turn_on"), put
    or take by where the object goes, and every class for a negated known verb ("unfold")."""
    first, *rest = verb.text.split()
    if any(first.startswith(x) and first[len(x) :] in ACTIONS for x in _NEGATING_PREFIXES):
        return set(ACTIONS.values())
    out = {c for p in rest for c in _PARTICLE_RULES_OUT.get(p, ())}
    for w in f.words[verb.at[-1] + 1 :]:
        if w in ("and", "then"):
            break
        if w in _GOALS or w in _SOURCES:
            out.add("take" if w in _GOALS else "put")
            break
    return out


def _readings(f: Frame, other: Frame, sense: Sense) -> set[frozenset[str]]:
    """The action sets ``f`` may have: each verb outside the table stays itself or takes a class
    of ``other`` that it fits."""
    targets = sorted({c for c in other.classes if not c.startswith("?")})
    choices: list[list[str]] = []
    for v in f.unknown:
        no = _ruled_out(f, v)
        fits = [
            c
            for c in targets
            if c not in no and sense.verb_fits(f, v, c, OPPOSITE_ACTIONS.get(c) not in no)
        ]
        choices.append(["?" + v.text, *fits])
    readings: set[frozenset[str]] = set()
    for combo in itertools.product(*choices):
        sub = dict(zip(("?" + v.text for v in f.unknown), combo, strict=True))
        readings.add(_fold(sub.get(c, c) for c in f.classes))
    return readings


def _actions_agree(a: Frame, b: Frame, sense: Sense | None) -> bool:
    if a.actions == b.actions:
        return True
    if sense is None or not (a.unknown or b.unknown):
        return False
    return bool(_readings(a, b, sense) & _readings(b, a, sense))


def _phrases_agree(pa: Phrase, pb: Phrase, sense: Sense | None) -> bool:
    if pa.head == pb.head and (pa.words <= pb.words or pb.words <= pa.words):
        return True
    if sense is None:
        return False
    ats_a, ats_b = pa.words - set(pa.nouns), pb.words - set(pb.nouns)
    na, nb = set(pa.nouns), set(pb.nouns)
    if not (ats_a <= ats_b or ats_b <= ats_a) or not na or not nb:
        return False
    if na < nb or nb < na:  # a compound for a shorter name: "the microwave oven", "the stove top"
        short, long = (pa, pb) if na < nb else (pb, pa)
        return sense.same_phrase(short.nouns, long.nouns)
    only_a, only_b = na - nb, nb - na
    if len(only_a) == 1 == len(only_b):  # one noun for another: "the fridge", "the refrigerator"
        return sense.same_noun(only_a.pop(), only_b.pop())
    return False


def agree(a: Frame, b: Frame, sense: Sense | None = None) -> tuple[bool, str]:
    """(may be the same instruction, why not): for de-duplication. With ``sense``, verbs outside
    the table and nouns that differ are compared by their embeddings (``annotate.senses``)."""
    if not _actions_agree(a, b, sense):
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
    for pa, pb in zip(a.phrases, b.phrases, strict=True):
        if not _phrases_agree(pa, pb, sense):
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

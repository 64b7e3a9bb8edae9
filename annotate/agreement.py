"""Whether two instruction frames (``annotate.frames``) may be the same instruction.

:func:`agree` (for de-duplication): the same action classes, the same attribute words, hands that
do not contradict, and object phrases that agree one by one: the same attributes, the same verb
("close the bottom drawer and open the top one" is not the reverse), no contradicting place
(:func:`place_kind`: "in" the cabinet is not "on top of" it) and object words of which one sequence
is a subsequence of the other (words may be dropped, "the bottom drawer of the cabinet" = "the
bottom drawer", never replaced or reordered: "stack the left bowl on the right bowl" is not "stack
the right bowl on the left bowl"). With a :class:`Sense` (``annotate.senses``, the embedding
model), ``agree`` also places what the tables lack: a verb outside ``ACTIONS`` (kept as "?verb")
may stand for an action class of the other sentence, unless an explicit guard rules it out
(``OPPOSITE_ACTIONS``; a particle: "shut off" is never "turn_on"; a goal or source preposition:
"toss it into" is no "take"; a negating prefix: "unfold"); one noun may stand for another, and a
compound for a shorter name ("the microwave oven" / "the microwave").

:func:`same_content` is stricter (object words equal) and :func:`simplifies` allows attributes and
the hand to be dropped, for augmentation.
"""

from __future__ import annotations

import itertools
from typing import Protocol

from annotate.frames import ACTIONS, PARTICLES, Frame, Phrase, Verb, fold_actions

__all__ = [
    "OPPOSITE_ACTIONS",
    "Sense",
    "action_forms",
    "agree",
    "place_kind",
    "same_content",
    "simplifies",
]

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

# In a container or on it: "put the bowl in the cabinet" is not "on (top of) the cabinet". Only
# for what has an inside apart from its top: "in the tray" is "on the tray", "on the rack" "in" it.
_ENCLOSURES = set(
    "cabinet drawer microwave oven fridge refrigerator box closet dishwasher wardrobe".split()
)
# What has shelves: "on the shelf" is "in" it, "on top of the shelf" another place.
_SHELVES = {"shelf", "rack", "bookshelf"}


def place_kind(head: str | None, place: str) -> str:
    """The place a phrase's preposition names, as far as it tells objects apart."""
    if head in _ENCLOSURES:
        return "in" if place == "in" else "on"  # on (top of) the cabinet
    if head in _SHELVES:
        return "top" if place == "top" else "on"
    return "on"  # "in the tray" is "on the tray"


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
    forms += [f"{v} {p}" for v, d in PARTICLES.items() for p, c in d.items() if c == action]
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
        readings.add(fold_actions(sub.get(c, c) for c in f.classes))
    return readings


def _actions_agree(a: Frame, b: Frame, sense: Sense | None) -> bool:
    if a.actions == b.actions:
        return True
    if sense is None or not (a.unknown or b.unknown):
        return False
    return bool(_readings(a, b, sense) & _readings(b, a, sense))


def _phrases_agree(pa: Phrase, pb: Phrase, sense: Sense | None) -> bool:
    # Attributes belong to their object: "the white mug in front of the yellow and white mug" is
    # not "the yellow and white mug in front of the white mug".
    if pa.attributes != pb.attributes:
        return False
    if pa.place and pb.place and place_kind(pa.head, pa.place) != place_kind(pa.head, pb.place):
        return False
    if pa.action and pb.action and pa.action != pb.action:
        return False  # "close the bottom drawer and open the top one" is not the other way round
    if pa.head == pb.head and (pa.words <= pb.words or pb.words <= pa.words):
        return True
    na, nb = set(pa.nouns), set(pb.nouns)
    if sense is None or not na or not nb:
        return False
    if na < nb or nb < na:  # a compound for a shorter name: "the microwave oven"
        short, long = (pa, pb) if na < nb else (pb, pa)
        if long.head_of and long.head not in short.nouns:
            return False  # "the shelf of the cabinet" is a part, not the cabinet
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

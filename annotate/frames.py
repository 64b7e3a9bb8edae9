"""What an instruction does to what: its actions, its object words and its hand, as a :class:`Frame`.

Embedding similarity alone cannot tell "open the drawer" from "close the drawer" (cosine 0.91 with
all-MiniLM-L6-v2) or the red block from the blue one. :func:`frame` reads a sentence into

- ``actions``: the set of action classes of its verbs (``ACTIONS``: synonyms map to one class,
  phrasal verbs by their particle, "turn the stove on" = "switch on the stove" = ``turn_on``; "pick X
  and place it" counts as ``put`` alone, since putting implies taking); a verb outside the table
  is kept as "?verb" (``Frame.unknown``) for ``annotate.agreement`` to place;
- ``keys``: its object and location words in order, each by its class (``NOUN_SYNONYMS``: "mug" =
  "cup"; plurals singular), with attribute words (colours, sides, positions, "under", "between")
  marked as such;
- ``phrases``: one :class:`Phrase` per object as the sentence means it (``_resolve``): its words,
  its head noun, the verb it belongs to and the place a preposition gives it ("in", "on", "top");
  "the right one" is the earlier object's noun, a repeated object is "it", objects joined by "and"
  come in a fixed order, a possessive is "of" ("the cabinet's top drawer" = "the top drawer of the
  cabinet"), a side or position before "of" is a place ("to the right of the plate", "-of"), one
  after its noun too ("the table center" = "the center of the table");
- ``hand``: "left" / "right" / "both" when a hand, gripper or arm is named ("the right-hand pot"
  names a side, not a hand).

State particles give a class with any verb outside put/take ("shut off the stove", "flip the stove
on"); a sentence without a verb that puts an object somewhere is a placement ("bowl on stove").
Whether two frames may be the same instruction is ``annotate.agreement``'s question.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

__all__ = [
    "ACTIONS",
    "NOUN_SYNONYMS",
    "PARTICLES",
    "Frame",
    "Phrase",
    "Verb",
    "frame",
    "fold_actions",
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
    # Stacking is putting one thing on another ("stack X on Y" = "put X on top of Y").
    **dict.fromkeys("stack pile".split(), "put"),
    **dict.fromkeys("push press nudge shove depress slide tap hit poke".split(), "push"),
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
PARTICLES: dict[str, dict[str, str]] = {
    "turn": {"on": "turn_on", "off": "turn_off"},
    "switch": {"on": "turn_on", "off": "turn_off"},
    "power": {"on": "turn_on", "off": "turn_off"},
    "pull": {"open": "open", "out": "open", "shut": "close", "closed": "close"},
    "slide": {"open": "open", "out": "open", "shut": "close", "closed": "close"},
    "push": {"shut": "close", "closed": "close", "open": "open"},
    "swing": {"open": "open", "shut": "close", "closed": "close"},
    "let": {"go": "release"},
}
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
_IE_NOUNS = set("cookie brownie pie tie movie smoothie zombie".split())  # "cookies" is no "cooky"
_COLOURS = set(
    "red blue green yellow white black orange purple pink brown gray grey silver golden".split()
)
# "-most" forms ("leftmost", "topmost") are read as their stem (``_unmost``).
_SIDES = {"left": "left", "right": "right"}
_POSITIONS = {
    "top": "top",
    "upper": "top",
    "highest": "top",
    "bottom": "bottom",
    "lower": "bottom",
    "lowest": "bottom",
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
    "behind": "back-of",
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
# The place a preposition names: in a container or on a surface (``annotate.agreement`` says
# where the two differ).
_PLACES = dict.fromkeys(("in", "into", "inside", "within"), "in") | dict.fromkeys(
    ("on", "onto", "upon", "atop"), "on"
)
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
    sits sit lies stands standing forward forwards ahead me i thats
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
# Words after "left hand"/"right hand" that show it is the hand, not a side ("the right-hand pot").
_NOT_OBJECTS = _IGNORE | _BOUNDARY | _HAND_NOUNS | {"and", "then"}
# Words that end what a possessive names ("the cabinet's top drawer, then ...").
_NOT_POSSESSED = _IGNORE | _BOUNDARY | set(ACTIONS) | set(PARTICLES)
_TOKEN = re.compile(r"'s\b|[^\W_]+", re.UNICODE)


@dataclass(frozen=True)
class Phrase:
    words: frozenset[str]  # object and attribute words
    head: str | None
    nouns: tuple[str, ...]  # object words in order
    place: str | None = None  # "in", "on" (``_PLACES``) or "top" ("on top of"), where said
    head_of: bool = False  # the head named before "of" ("the shelf of the cabinet")
    action: str | None = None  # the class of the verb it belongs to (None: outside the table)

    @property
    def attributes(self) -> frozenset[str]:
        return self.words - set(self.nouns)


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


def _unmost(w: str) -> str:
    """ "frontmost" is "front", "uppermost" "upper" ("left-most" loses its "most" as a word)."""
    stem = w[:-4]
    return stem if w.endswith("most") and (stem in _SIDES or stem in _POSITIONS) else w


def _singular(w: str) -> str:
    if w in NOUN_SYNONYMS:
        return NOUN_SYNONYMS[w]
    if w[:-1] in _IE_NOUNS:
        return w[:-1]
    if len(w) > 3 and w.endswith("ies"):
        w = w[:-3] + "y"
    elif len(w) > 3 and w.endswith(("ches", "shes", "xes", "sses")):
        w = w[:-2]
    elif len(w) > 3 and w.endswith("s") and not w.endswith(("ss", "us", "is")):
        w = w[:-1]
    return NOUN_SYNONYMS.get(w, w)


def _words(text: str) -> list[str]:
    """Lower-case words, a possessive read as "of": "the cabinet's top drawer" = "the top drawer
    of the cabinet" (so the possessed noun stays the head)."""
    text = unicodedata.normalize("NFKC", text).lower().replace("\u2019", "'")
    words = [_unmost(w) for w in _TOKEN.findall(text) if w != "most"]
    while "'s" in words:
        k = words.index("'s")
        owner = words[k - 1] if k else ""
        end = k + 1
        while end < min(len(words), k + 4) and words[end] not in _NOT_POSSESSED:
            end += 1
        if not owner or owner in _IGNORE or end == k + 1:
            del words[k]
            continue
        words[k - 1 : end] = [*words[k + 1 : end], "of", "the", owner]
    return words


def frame(text: str) -> Frame:
    words = _words(text)
    acts: dict[int, str] = {}  # the action class of the verb at each index
    hand: str | None = None
    skip: set[int] = set()
    # Hand phrases first: "(the) left|right|both hand(s)/gripper(s)/arm(s)", but not a side
    # before an object ("the right-hand moka pot").
    for i, w in enumerate(words):
        if w in _HAND_NOUNS:
            prev = words[i - 1] if i else ""
            nxt = words[i + 1] if i + 1 < len(words) else ""
            if w == "hand" and prev in _SIDES and nxt and nxt not in _NOT_OBJECTS | set(ACTIONS):
                skip.add(i)
            elif prev in ("left", "right", "both"):
                hand = prev
                skip |= {i - 1, i}
            else:
                skip.add(i)
    # "on (the) top of X" is "on X", a place "top" (``annotate.agreement.place_kind``), and "off
    # the top of X" "off X".
    on_top: set[int] = set()
    for i in range(len(words) - 2):
        if words[i] in ("on", "onto", "at", "off", "from"):
            t = i + 2 if words[i + 1] == "the" and i + 3 < len(words) else i + 1
            if words[t] == "top" and words[t + 1] == "of":
                skip |= set(range(i + 1, t + 1))
                on_top.add(i)
    # Phrasal verbs: a verb with a particle within the next four words.
    for i, w in enumerate(words):
        if i in skip:
            continue
        if w in PARTICLES:
            for j in range(i + 1, min(len(words), i + 8)):
                if words[j] in ("and", "then"):
                    break
                if words[j] in PARTICLES[w] and j not in skip and not _is_preposition(words, j):
                    acts[i] = PARTICLES[w][words[j]]
                    skip |= {i, j}
                    break
            else:
                if w in ACTIONS:
                    acts[i] = ACTIONS[w]
                    skip.add(i)
                # else a verb outside the table ("pull the block out of the drawer"): below
            continue
        if (
            w in ACTIONS
            and w not in ("open", "close")
            or (w in ("open", "close") and _is_verb_position(words, i))
        ):
            sp = _state_particle(words, i, skip, ACTIONS[w])
            acts[i] = _STATE_PARTICLES[words[sp]] if sp is not None else ACTIONS[w]
            skip |= {i} if sp is None else {i, sp}
    unknown = _unknown_verbs(words, skip, acts)
    actions = [c for _, c in sorted(acts.items())]
    verbs = {i for i in skip if words[i] in ACTIONS or words[i] in PARTICLES}
    verbs |= {i for v in unknown for i in v.at}
    phrases: list[_Draft] = []
    cur = _Draft()
    action: str | None = None  # of the last verb read

    def close_phrase(
        after_verb: bool, place: str | None = None, word: str = "", conj: bool = False
    ) -> None:
        nonlocal cur
        if not cur.nouns and not after_verb:
            if cur.attrs and all(a[1:] in _RELATIONS.values() for a in cur.attrs):
                cur.place = place or cur.place  # "next to the plate": the relation is the plate's
                return
            if not cur.attrs and word in _VERB_PARTICLES:
                return  # "pick up the bowl": still the verb's object
        if cur.nouns or cur.attrs or cur.one:
            phrases.append(cur)
        carried = cur.place if not cur.nouns else None
        cur = _Draft(after_verb=after_verb, place=place or carried, action=action, conj=conj)

    for i, w in enumerate(words):
        prev, nxt = words[i - 1] if i else "", words[i + 1] if i + 1 < len(words) else ""
        if w == "and" and prev in _COLOURS and nxt in _COLOURS:
            continue  # one object of two colours: "the yellow and white mug"
        if i in skip and i not in verbs:
            continue  # a verb's particle ("turn on the stove"), a hand, "top" of "on top of"
        if i in verbs or w in _BOUNDARY:
            action = acts.get(i, action)
            place = "top" if i in on_top and w in _PLACES else _PLACES.get(w)
            conj = w == "and" and i + 1 not in verbs and nxt != "then"
            close_phrase(after_verb=i in verbs, place=place, word=w, conj=conj)
            if w in _RELATIONS:
                cur.attrs.append("@" + _RELATIONS[w])
            continue
        if w == "of" and cur.nouns and cur.head is None:
            cur.head = cur.nouns[-1]
            continue
        if w in ("one", "ones") and not cur.nouns and (cur.attrs or prev in _DETERMINERS):
            cur.one = True  # "the right one", "the one on the left": an earlier phrase's noun
            continue
        if i in skip or w in _IGNORE or w in _WRAPPERS or w in ("open", "close", "shut", "closed"):
            continue  # "open" here is an adjective ("the open drawer")
        if (w in _SIDES or w in _POSITIONS) and nxt == "of" and cur.nouns:
            close_phrase(after_verb=False)  # "the pudding left of the plate": a place of its own
        if w in _COLOURS:
            cur.attrs.append("@" + w)
        elif w in _SIDES:
            cur.attrs.append("@" + _SIDES[w] + _of(words, i))
        elif w in _POSITIONS and cur.nouns and _ends_phrase(words, i, verbs):
            # A place after its object: "on the stove top" is "on top of the stove", "the table
            # center" "the center of the table".
            if _POSITIONS[w] == "top" and cur.place in ("on", "top"):
                cur.place = "top"
            else:
                cur.attrs.append("@" + _POSITIONS[w] + "-of")
        elif w in _POSITIONS:
            cur.attrs.append("@" + _POSITIONS[w] + _of(words, i))
        elif w in _COUNTS and _is_count(words, i):
            cur.attrs.append("@" + _COUNTS[w])
        elif w.isdigit():
            cur.attrs.append("@" + w)
        elif w not in _COUNTS:
            cur.nouns.append(_singular(w))
    if cur.nouns or cur.attrs or cur.one:
        phrases.append(cur)
    merged = _resolve(phrases)
    lead = [d for d in merged if d.action is None]  # read before any verb
    if len(lead) > 1 and any(d.place for d in lead[1:]):
        actions = ["put", *actions]  # a terse placement: "bowl on stove", "pudding into the drawer"
        for d in lead:
            d.action = "put"
    folded = fold_actions(actions)

    def of_phrase(c: str | None) -> str | None:
        # Take and put move an object alike ("pick up X and put it" = "put X"); the frame's
        # actions tell them apart.
        if c is None or c.startswith("?"):
            return None
        return "put" if c == "take" else c

    return Frame(
        folded,
        tuple(k for d in merged for k in (*d.attrs, *d.nouns)),
        hand,
        tuple(
            Phrase(
                frozenset([*d.nouns, *d.attrs]),
                d.head_noun,
                tuple(d.nouns),
                d.place,
                d.head is not None,
                of_phrase(d.action),
            )
            for d in merged
        ),  # fmt: skip
        tuple(words),
        tuple(actions),
        unknown,
    )


@dataclass
class _Draft:
    """A noun phrase while it is read."""

    nouns: list[str] = field(default_factory=list)
    attrs: list[str] = field(default_factory=list)
    head: str | None = None
    after_verb: bool = False  # the object of a verb (not of a preposition)
    one: bool = False  # "the right one"
    place: str | None = None  # "in", "on" or "top", by the preposition before it
    action: str | None = None  # of the verb it follows
    conj: bool = False  # joined to the phrase before by "and" ("the soup and the butter")

    @property
    def head_noun(self) -> str | None:
        """The noun before "of" ("the shelf of the cabinet"), else the last."""
        return self.head or (self.nouns[-1] if self.nouns else None)


def _of(words: list[str], i: int) -> str:
    """ "-of" for a side or position that names a place by an object ("to the right of the plate",
    "the right side of the plate", "the top of the cabinet"), not an object's ("the right plate")."""
    j = i + 2 if i + 1 < len(words) and words[i + 1] in ("side", "end", "edge") else i + 1
    if j < len(words) and words[j] == "of" or i and words[i - 1] in ("its", "their"):
        return "-of"  # "on its left" is "on the left of it"
    return ""


def _family(attr: str) -> str:
    w = attr[1:].removesuffix("-of")
    if w in _COLOURS:
        return "colour"
    return "side" if w in _SIDES.values() else "position" if w in _POSITIONS.values() else w


def _resolve(phrases: list[_Draft]) -> list[_Draft]:
    """Phrases as the sentence means them: a phrase of attributes only ("on the left") joins the
    phrase before it; "the right one" takes the noun (and the other attributes) of the last phrase
    with an attribute of the same kind ("the left plate ... the right one"); a verb's object that
    repeats an earlier phrase ("put the pudding in the top drawer and close the drawer") is that
    phrase again, as "close it" would be; objects joined by "and" in any order."""
    joined: list[_Draft] = []
    for d in phrases:
        if not d.nouns and not d.one and joined:
            joined[-1].attrs.extend(d.attrs)
        elif joined and not joined[-1].nouns and not joined[-1].one:
            last = joined[-1]
            joined[-1] = replace(
                d, attrs=last.attrs + d.attrs, after_verb=last.after_verb,
                place=d.place or last.place, action=last.action or d.action,
            )  # fmt: skip
        else:
            joined.append(replace(d, nouns=[*d.nouns], attrs=[*d.attrs]))
    merged: list[_Draft] = []
    for d in joined:
        if d.one and not d.nouns:
            kinds = {_family(a) for a in d.attrs}
            for ref in reversed(merged):
                if ref.nouns and kinds & {_family(a) for a in ref.attrs}:
                    keep = [a for a in ref.attrs if _family(a) not in kinds]
                    d = replace(d, nouns=[*ref.nouns], attrs=[*keep, *d.attrs], head=ref.head)
                    break
        if d.after_verb and d.nouns and any(_repeats(d, ref) for ref in merged):
            continue
        if "@next" in d.attrs and any(a.endswith("-of") for a in d.attrs):
            d.attrs.remove("@next")  # "next to the plate, on its left" is "left of the plate"
        merged.append(d)
    return _sort_coordinated(merged)


def _sort_coordinated(phrases: list[_Draft]) -> list[_Draft]:
    """Objects joined by "and" under one verb and one place, in a fixed order: "put the butter and
    the soup in the basket" = "put the soup and the butter in the basket", "between the ramekin
    and the plate" = "between the plate and the ramekin" (the relation stays with the first)."""
    out: list[_Draft] = []
    run: list[_Draft] = []
    for d in [*phrases, None]:
        if (
            d is not None
            and run
            and d.conj
            and (d.place, d.action) == (run[0].place, run[0].action)
        ):
            run.append(d)
            continue
        if len(run) > 1:
            rel = [a for a in run[0].attrs if a[1:] in _RELATIONS.values()]
            run[0].attrs = [a for a in run[0].attrs if a not in rel]
            run.sort(key=lambda r: (r.nouns, sorted(r.attrs)))
            run[0].attrs = rel + run[0].attrs
        out += run
        run = [d] if d is not None else []
    return out


def _repeats(d: _Draft, ref: _Draft) -> bool:
    return (
        d.head_noun == ref.head_noun
        and set(d.attrs) <= set(ref.attrs)
        and (_is_subsequence(d.nouns, ref.nouns))
    )


def _is_subsequence(short: Iterable[str], long: Iterable[str]) -> bool:
    it = iter(long)
    return all(w in it for w in short)


def _is_count(words: list[str], i: int) -> bool:
    """A count word before a noun ("both moka pots", "both of the moka pots", "a pair of bowls"),
    not "both" of "both the soup and the sauce" nor a pronoun ("put both in the tray")."""
    nxt = words[i + 1] if i + 1 < len(words) else ""
    if nxt == "of":
        after = words[i + 2] if i + 2 < len(words) else ""
        return after not in ("them", "it", "these", "those", "which")
    return bool(nxt) and nxt not in _IGNORE and nxt not in _BOUNDARY


def _is_preposition(words: list[str], j: int) -> bool:
    """A particle that opens a prepositional phrase: "out of the drawer", "off of the plate"."""
    return words[j] in ("out", "off") and j + 1 < len(words) and words[j + 1] == "of"


def fold_actions(classes: Iterable[str]) -> frozenset[str]:
    acts = set(classes)
    if "put" in acts:
        acts.discard("take")
    return frozenset(acts)


def _state_particle(words: list[str], i: int, skip: set[int], action: str = "") -> int | None:
    """The index of a state particle right after the verb at ``i`` or ending its clause. After
    put/take "on"/"off" are prepositions ("take the pot off the stove"), after push too ("press on
    the button"), where only "push it shut" names a state."""
    if action in ("take", "put"):
        return None
    end = i + 1
    while end < len(words) and words[end] not in ("and", "then"):
        end += 1
    for j in (i + 1, end - 1):
        if i < j < len(words) and j not in skip and words[j] in _STATE_PARTICLES:
            if action == "push" and words[j] in ("on", "off"):
                continue
            return j
    return None


def _unknown_verbs(words: list[str], skip: set[int], acts: dict[int, str]) -> tuple[Verb, ...]:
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
        if w in _NOT_VERBS or w in ACTIONS or w.isdigit() or i + 1 in skip:
            continue
        j = _state_particle(words, i, skip)
        if j is not None and not _determined(words, i, j):
            j = None  # "bowl on stove": no verb, a terse placement (``frame``)
        if j is not None:
            acts[i] = _STATE_PARTICLES[words[j]]
            skip |= {i, j}
        elif nxt in _VERB_PARTICLES and (i + 2 == len(words) or words[i + 2] in _DETERMINERS):
            found.append(Verb(f"{w} {nxt}", (i, i + 1)))
        elif nxt in _DETERMINERS:
            found.append(Verb(w, (i,)))
        else:
            continue
        skip.add(i)
    for v in found:
        acts[v.at[0]] = "?" + v.text
        skip.update(v.at)
    return tuple(found)


def _determined(words: list[str], i: int, j: int) -> bool:
    """A word outside the tables is a verb with a state particle only where an object phrase
    shows it: "flip on the light", "flip the light on" (not "bowl on stove")."""
    after = words[j + 1] if j + 1 < len(words) else ""
    return (j == i + 1 and after in _DETERMINERS) or (j > i + 1 and words[i + 1] in _DETERMINERS)


def _ends_phrase(words: list[str], i: int, verbs: set[int]) -> bool:
    return i + 1 == len(words) or words[i + 1] in _BOUNDARY or i + 1 in verbs


def _is_verb_position(words: list[str], i: int) -> bool:
    """'open'/'close' as a verb: not right after an article ("the open drawer")."""
    return not (i and words[i - 1] in ("the", "a", "an", "is", "are", "be"))

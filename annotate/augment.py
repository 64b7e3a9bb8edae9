"""Language augmentation by grammar: rewrites and simplified variants of a step label, from its fields.

A label is ``(primitive, object, hand)``. A *rewrite* combines a verb phrase that means the
primitive (``VERBS``), the full object with its attributes, and a hand phrase (``_HAND_NP``) in one
of the sentence frames (``_FRAMES``). A *simplified* variant drops the hand, the object's attributes
("red cup" -> "cup", its last word), or both (RDT2: "Place the knife on the left."). So every
variant keeps the primitive's meaning and, unless simplified away, the object and the hand.

The candidates are shuffled by a ``random.Random`` seeded with the seed and the label (stable across
runs and platforms), then taken greedily, first keeping only those that differ clearly
(similarity < ``_SPREAD``) from every one taken and from the canonical sentence, then filling up to
the count with any that are not near duplicates (``annotate.textsim.near_duplicate``): no two
variants of a label, nor a variant and the sentence, are exact or near duplicates.
"""

from __future__ import annotations

import random
from dataclasses import replace
from typing import Any

from annotate.textsim import near_duplicate, normalize, similarity
from schemas.labels import UNKNOWN_OBJECT, LabelsDocument, Variants, render_sentence

__all__ = ["VERBS", "generate_variants", "augment_doc", "N_REWRITES", "N_SIMPLIFIED"]

N_REWRITES = 16
N_SIMPLIFIED = 3
_SPREAD = 0.75

# Verb phrases per primitive; "{o}" is the object noun phrase.
VERBS: dict[str, tuple[str, ...]] = {
    "reach": ("reach for {o}", "reach toward {o}", "reach out for {o}", "approach {o}"),
    "grasp": ("grasp {o}", "grab {o}", "grip {o}", "take hold of {o}", "seize {o}"),
    "lift": ("pick up {o}", "lift {o}", "raise {o}", "lift up {o}", "pick {o} up"),
    "move": ("move {o}", "carry {o}", "transport {o}", "shift {o}", "bring {o} over"),
    "place": ("place {o}", "put down {o}", "set down {o}", "set {o} down", "lay down {o}"),
    "release": ("release {o}", "let go of {o}", "let {o} go", "open the fingers to release {o}"),
    "wipe": (
        "wipe {o}",
        "wipe the surface with {o}",
        "scrub the surface with {o}",
        "clean the surface with {o}",
    ),
    "shake": ("shake {o}", "give {o} a shake", "shake {o} up and down", "jiggle {o}"),
    "press": ("press {o}", "push {o}", "press down on {o}", "push down on {o}"),
    "pour": ("pour {o}", "pour from {o}", "tip {o} to pour", "pour out {o}"),
    "open": ("open {o}", "pull open {o}", "pull {o} open", "slide {o} open"),
    "close": ("close {o}", "shut {o}", "push {o} shut", "slide {o} closed"),
    "fold": ("fold {o}", "fold up {o}", "fold over {o}", "fold {o} over"),
    "other": ("manipulate {o}", "handle {o}", "work with {o}", "interact with {o}"),
}
_HAND_NP = {
    "right": ("the right hand", "the right gripper", "the right arm"),
    "left": ("the left hand", "the left gripper", "the left arm"),
    "both": ("both hands", "both grippers", "both arms"),
}
# Sentence frames: {v} verb phrase, {h} hand noun phrase.
_FRAMES = (
    "{v} using {h}",
    "{v} with {h}",
    "use {h} to {v}",
    "with {h}, {v}",
    "using {h}, {v}",
    "have {h} {v}",
    "let {h} {v}",
    "take {h} and {v}",
    "now {v} with {h}",
    "{h} should {v}",
    "{v} carefully with {h}",
)
_SIMPLE_FRAMES = ("{v}", "now {v}", "{v} carefully")


def _object_phrases(obj: str) -> tuple[str, str]:
    """(full, head): "red cup" -> ("the red cup", "the cup"); unknown -> "the object"."""
    words = " ".join(obj.split())
    if not words or words.lower() == UNKNOWN_OBJECT:
        return "the object", "the object"
    lower = words.lower()
    if lower.startswith(("the ", "a ", "an ")):
        words = words.split(" ", 1)[1]
    return f"the {words}", f"the {words.split()[-1]}"


def _sentence(template: str, **kw) -> str:
    text = template.format(**kw)
    return text[0].upper() + text[1:] + "."


def _pick(candidates: list[str], taken: list[str], count: int, avoid: list[str]) -> list[str]:
    out: list[str] = []
    seen = {normalize(t) for t in taken + avoid}
    for spread in (True, False):
        for c in candidates:
            if len(out) >= count:
                return out
            if c in out or normalize(c) in seen:
                continue
            others = taken + avoid + out
            if any(near_duplicate(c, t) for t in others):
                continue
            if not spread or all(similarity(c, t) < _SPREAD for t in others):
                out.append(c)
                seen.add(normalize(c))
    return out


def generate_variants(
    primitive: str,
    obj: str,
    hand: str,
    seed: int = 0,
    n_rewrites: int = N_REWRITES,
    n_simplified: int = N_SIMPLIFIED,
    sentence: str | None = None,
) -> dict[str, list[str]]:
    """``{"rewrites": [...], "simplified": [...]}`` for one label, deterministic by ``seed``."""
    if primitive not in VERBS:
        raise ValueError(f"unknown primitive {primitive!r}")
    if hand not in _HAND_NP:
        raise ValueError(f"unknown hand {hand!r}")
    sentence = sentence or render_sentence(primitive, obj, hand)
    full, head = _object_phrases(obj)
    rng = random.Random(f"{seed}|{primitive}|{normalize(obj)}|{hand}")
    rewrites = [
        _sentence(f, v=v.format(o=full), h=h)
        for v in VERBS[primitive]
        for h in _HAND_NP[hand]
        for f in _FRAMES
    ]
    rng.shuffle(rewrites)
    chosen = _pick(rewrites, [], n_rewrites, [sentence])
    simple: list[str] = []
    # Drop the hand, the attributes, or both; each kind first so all three appear.
    kinds = [(full, None), (head, "h"), (head, None)] if head != full else [(full, None)]
    for o, keep_hand in kinds:
        cands = [
            _sentence(f, v=v.format(o=o))
            if keep_hand is None
            else _sentence(g, v=v.format(o=o), h=h)
            for v in VERBS[primitive]
            for f in _SIMPLE_FRAMES
            for g in _FRAMES[:3]
            for h in _HAND_NP[hand][:1]
        ]
        cands = list(dict.fromkeys(cands))
        rng.shuffle(cands)
        simple += _pick(cands, chosen + simple, 1, [sentence])
    if len(simple) < n_simplified:
        pool = list(
            dict.fromkeys(
                _sentence(f, v=v.format(o=o))
                for v in VERBS[primitive]
                for f in _SIMPLE_FRAMES
                for o in (full, head)
            )
        )
        rng.shuffle(pool)
        simple += _pick(pool, chosen + simple, n_simplified - len(simple), [sentence])
    return {"rewrites": chosen, "simplified": simple[: max(n_simplified, len(simple))]}


def augment_doc(
    doc: LabelsDocument, seed: int = 0, force: bool = False, paraphraser: Any = None
) -> tuple[LabelsDocument, int, int]:
    """Fill every step's variants; keeps a person's variants unless ``force``. With
    ``paraphraser`` (``annotate.paraphrase.LLMParaphraser``) the variants come from its model.

    Returns (document, steps augmented, steps kept as a person edited them).
    """
    steps, done, kept = [], 0, 0
    for st in doc.steps:
        edited = "variants" in st.provenance.edited_fields
        if edited and not force:
            steps.append(st)
            kept += 1
            continue
        if paraphraser is not None:
            v = paraphraser.variants(st.to_json(), seed)
        else:
            v = generate_variants(st.primitive, st.object, st.hand, seed, sentence=st.sentence)
        steps.append(replace(st, variants=Variants(tuple(v["rewrites"]), tuple(v["simplified"]))))
        done += 1
    return replace(doc, steps=tuple(steps)), done, kept

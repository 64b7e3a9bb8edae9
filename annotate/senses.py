"""Word and phrase similarity from the packaged sentence model, for what the frame tables lack.

:func:`annotate.agreement.agree` compares the action classes and object words of two instructions by
its tables. With a :class:`EmbeddingSense` it also compares, by all-MiniLM-L6-v2 embeddings
(:mod:`annotate.embed`), what the tables do not list:

- a verb outside the action table ("flick the switch", "fire up the stove") may stand for an action
  class of the other sentence when the sentence with one of that class's verbs in its place keeps
  the meaning (cosine >= ``VERB_FIT``: "flick the switch" / "press the switch" 0.83) and is closer,
  by ``VERB_MARGIN``, than with a verb of the opposite class (``agreement.OPPOSITE_ACTIONS``: the
  embedding puts "open" and "close the drawer" at 0.91, so only the comparison, never the level,
  separates them; "fire up the stove" is 0.862 to "turn on" and 0.819 to "turn off", margin
  0.043, while "kill the stove" leans the wrong way by 0.012 and "douse the stove" by 0.023, so
  the margin is 0.03); the explicit guards of ``frames`` come first (a particle that rules a class
  out, "un-"/"dis-" on a known verb);
- one noun for another ("mug" / "cup", "cupboard" / "cabinet"): the two words' cosine >=
  ``NOUN_SAME``;
- a compound for a shorter name ("the microwave oven" / "the microwave", "the stove top" / "the
  stove"): the cosine of the two noun sequences >= ``PHRASE_SAME`` ("the cabinet shelf" / "the
  cabinet" is another place, 0.80).

Colours, sides, positions, relations, counts and the hand stay exact words (``frames``): the model
cannot be trusted with them.

Thresholds, chosen on the labelled set and the first held-out set (``annotate.textsim``; each swept
with the others fixed; precision / recall / merges across tasks on labelled | first held-out):
``VERB_FIT`` 0.6 to 0.85 all 1.000 / 0.997 / 0 | 1.000 / 1.000 / 0, 0.9 loses held-out recall
(0.953); ``NOUN_SAME`` 0.6 to 0.8 the same, 0.5 merges 2 ("the cookies box" = "the stove", 0.77)
and 0.4 merges 12; ``PHRASE_SAME`` 0.82 the same, 0.78 and below merge "the cabinet shelf" with "the
cabinet" (3), 0.85 loses held-out recall (0.972). Those sets have no verb outside the table with an
opposite, so ``VERB_MARGIN`` comes from the probes named above. The second held-out set measured
the whole (``annotate.textsim``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from annotate.agreement import OPPOSITE_ACTIONS, action_forms
from annotate.frames import Frame, Verb

if TYPE_CHECKING:
    from annotate.embed import Embedder

__all__ = ["VERB_FIT", "VERB_MARGIN", "NOUN_SAME", "PHRASE_SAME", "EmbeddingSense"]

VERB_FIT = 0.80
VERB_MARGIN = 0.03
NOUN_SAME = 0.70
PHRASE_SAME = 0.82


class EmbeddingSense:
    """:class:`annotate.agreement.Sense` by the embedder's cosines (memoised by the embedder)."""

    def __init__(
        self,
        embedder: Embedder,
        verb_fit: float = VERB_FIT,
        verb_margin: float = VERB_MARGIN,
        noun_same: float = NOUN_SAME,
        phrase_same: float = PHRASE_SAME,
    ) -> None:
        self.embedder = embedder
        self.verb_fit = verb_fit
        self.verb_margin = verb_margin
        self.noun_same = noun_same
        self.phrase_same = phrase_same
        self._fit: dict[tuple[tuple[str, ...], tuple[int, ...], str], float] = {}

    def _best_fit(self, f: Frame, verb: Verb, action: str) -> float:
        """The highest cosine of the sentence to itself with a verb of ``action`` for ``verb``."""
        key = (f.words, verb.at, action)
        if key not in self._fit:
            text = " ".join(f.words)
            first, drop = verb.at[0], set(verb.at[1:])

            def put_in(form: str) -> str:
                return " ".join(
                    form if k == first else w for k, w in enumerate(f.words) if k not in drop
                )

            variants = [put_in(form) for form in action_forms(action)]
            vectors = self.embedder.encode([text, *variants])
            self._fit[key] = float((vectors[1:] @ vectors[0]).max()) if variants else 0.0
        return self._fit[key]

    def verb_fits(self, f: Frame, verb: Verb, action: str, versus_opposite: bool) -> bool:
        fit = self._best_fit(f, verb, action)
        if fit < self.verb_fit:
            return False
        opposite = OPPOSITE_ACTIONS.get(action) if versus_opposite else None
        return opposite is None or fit - self._best_fit(f, verb, opposite) >= self.verb_margin

    def same_noun(self, a: str, b: str) -> bool:
        return self.embedder.cosine(a, b) >= self.noun_same

    def same_phrase(self, short: tuple[str, ...], long: tuple[str, ...]) -> bool:
        return self.embedder.cosine(" ".join(short), " ".join(long)) >= self.phrase_same

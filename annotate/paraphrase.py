"""Language augmentation by an LLM: rewrites and simplified variants of a step from any
OpenAI-compatible chat-completions server (``annotate.chat``, the VLM labeller's client).

One request per step: the system prompt asks for ``n_rewrites`` paraphrases that keep the hand,
object and action, and ``n_simplified`` shorter variants that drop the hand or the object's
details as RDT2's examples do ("Place the knife on the left."), as ``{"rewrites": [...],
"simplified": [...]}``. Every variant of the reply is checked:

- a string of 2 to ``MAX_WORDS`` words;
- not an exact or near duplicate (``textsim``: normalised text, lexical rule) of the sentence, of
  another variant kept, or of the grammar's own sentence;
- its meaning: a rewrite names the same action classes, object words and hand as the sentence
  (``agreement.same_content``); a simplified one the same actions and object head, attributes and
  the hand optional (``agreement.simplifies``).

A reply that is not JSON, or gives too few good variants, is asked again (``retries``, with the
reasons); what is still missing is filled from the grammar (``annotate.augment``), so a step always
gets its full count. Replies are cached by the sha256 of the request (model + messages) as JSON
files in ``cache_dir`` (written atomically), so a re-run sends nothing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from annotate.agreement import same_content, simplifies
from annotate.augment import N_REWRITES, N_SIMPLIFIED, generate_variants
from annotate.chat import ChatError, chat, parse_json_object
from annotate.frames import frame
from annotate.textsim import near_duplicate, normalize
from schemas.atomic import write_text_atomic

__all__ = ["LLMParaphraser", "ParaphraseStats", "check_variants", "MAX_WORDS"]

MAX_WORDS = 24

_SYSTEM = (
    "You write language variants of one step of a robot demonstration, for training a "
    "vision-language-action model. Given the step's instruction, primitive, object and hand, "
    "reply with one JSON object "
    '{"rewrites": [str, ...], "simplified": [str, ...]}. '
    "rewrites: {n} paraphrases of the instruction that keep its action, its object with all its "
    "attributes, and its hand; vary the verb, the word order and the sentence frame. "
    "simplified: {m} shorter instructions that keep the action and the object but drop the hand, "
    'the object\'s attributes, or both (e.g. "Place the knife on the left."). '
    "Each is one imperative sentence of at most {w} words; no two alike; none equal to the "
    "instruction."
)


@dataclass
class ParaphraseStats:
    steps: int = 0
    from_model: int = 0  # variants the model gave and the checks kept
    from_grammar: int = 0  # variants filled from the grammar
    requests: int = 0  # sent to the server
    cached: int = 0  # replies read from the cache
    rejected: int = 0  # variants refused by the checks
    notes: list[str] = field(default_factory=list)


def check_variants(
    sentence: str, candidates: Any, kind: str, taken: list[str]
) -> tuple[list[str], list[str]]:
    """(accepted, reasons for the refused) for a reply's ``kind`` list ("rewrites" or
    "simplified"); ``taken``: texts the new ones may not duplicate (grows as they are accepted)."""
    if not isinstance(candidates, list):
        return [], [f"{kind} is not a list"]
    original = frame(sentence)
    ok, why = [], []
    for k, c in enumerate(candidates):
        where = f"{kind}[{k}]"
        if not isinstance(c, str) or not c.strip():
            why.append(f"{where}: not a non-empty string")
            continue
        c = " ".join(c.split())
        n = len(c.split())
        if not 2 <= n <= MAX_WORDS:
            why.append(f"{where}: {n} words (2 to {MAX_WORDS})")
            continue
        if any(normalize(c) == normalize(t) or near_duplicate(c, t) for t in [sentence, *taken]):
            why.append(f"{where}: duplicates the sentence or another variant: {c!r}")
            continue
        good, reason = (same_content if kind == "rewrites" else simplifies)(original, frame(c))
        if not good:
            why.append(f"{where}: {reason}: {c!r}")
            continue
        ok.append(c)
        taken.append(c)
    return ok, why


@dataclass
class LLMParaphraser:
    base_url: str
    model: str
    api_key: str = ""
    cache_dir: Path | None = None
    timeout_s: float = 60.0
    retries: int = 1
    n_rewrites: int = N_REWRITES
    n_simplified: int = N_SIMPLIFIED
    stats: ParaphraseStats = field(default_factory=ParaphraseStats)

    def _messages(self, step: dict[str, Any], feedback: list[str]) -> list[dict[str, Any]]:
        system = (
            _SYSTEM.replace("{n}", str(self.n_rewrites))
            .replace("{m}", str(self.n_simplified))
            .replace("{w}", str(MAX_WORDS))
        )
        user: dict[str, Any] = {
            "instruction": step["sentence"],
            "primitive": step["primitive"],
            "object": step["object"],
            "hand": step["hand"],
        }
        if feedback:
            user["previous_reply_problems"] = feedback[:20]
        return [
            {"role": "system", "content": system},
            {"role": "user", "content": json.dumps(user, ensure_ascii=False)},
        ]

    def _ask(self, messages: list[dict[str, Any]]) -> str:
        key = hashlib.sha256(
            json.dumps({"model": self.model, "messages": messages}, sort_keys=True).encode()
        ).hexdigest()
        path = self.cache_dir / f"{key}.json" if self.cache_dir else None
        if path is not None and path.is_file():
            try:
                content = json.loads(path.read_text(encoding="utf-8"))["content"]
                if isinstance(content, str):
                    self.stats.cached += 1
                    return content
            except (OSError, ValueError, KeyError, TypeError):
                pass  # a damaged cache entry is asked again and rewritten
        self.stats.requests += 1
        content = chat(self.base_url, self.model, self.api_key, messages, self.timeout_s)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(
                path,
                json.dumps({"model": self.model, "messages": messages, "content": content}) + "\n",
            )
        return content

    def variants(self, step: dict[str, Any], seed: int = 0) -> dict[str, list[str]]:
        """``{"rewrites": [...], "simplified": [...]}`` for one labels step."""
        self.stats.steps += 1
        sentence = step["sentence"]
        got: dict[str, list[str]] = {"rewrites": [], "simplified": []}
        taken: list[str] = []
        feedback: list[str] = []
        where = f"step {step.get('step_id', '?')} ({sentence!r})"
        for _attempt in range(1 + max(0, self.retries)):
            try:
                reply = parse_json_object(self._ask(self._messages(step, feedback)))
            except ChatError as exc:
                feedback = [str(exc)]
                self.stats.notes.append(f"{where}: LLM reply refused: {exc}")
                continue
            feedback = []
            for kind in ("rewrites", "simplified"):
                need = (self.n_rewrites if kind == "rewrites" else self.n_simplified) - len(
                    got[kind]
                )
                ok, why = check_variants(sentence, reply.get(kind, []), kind, taken)
                got[kind] += ok[: max(0, need)]
                self.stats.rejected += len(why)
                feedback += why
            if (
                len(got["rewrites"]) >= self.n_rewrites
                and len(got["simplified"]) >= self.n_simplified
            ):
                break
        self.stats.from_model += len(got["rewrites"]) + len(got["simplified"])
        short = self.n_rewrites - len(got["rewrites"]) + self.n_simplified - len(got["simplified"])
        if short > 0:
            grammar = generate_variants(
                step["primitive"], step["object"], step["hand"], seed, sentence=sentence
            )
            for kind, n in (("rewrites", self.n_rewrites), ("simplified", self.n_simplified)):
                for t in grammar[kind]:
                    if len(got[kind]) >= n:
                        break
                    if not any(normalize(t) == normalize(x) or near_duplicate(t, x) for x in taken):
                        got[kind].append(t)
                        taken.append(t)
                        self.stats.from_grammar += 1
            self.stats.notes.append(f"{where}: {short} variant(s) filled from the grammar")
        return got

"""Labeller backends behind one interface: ``backend.steps(ctx, doc) -> (doc, notes)``.

- :class:`RuleLabeler` (default, offline): the motion-cue rules of :mod:`annotate.steps`.
- :class:`VLMLabeler`: the rule-based proposal, sent with keyframes to an OpenAI-compatible
  chat-completions server (``annotate.vlm``); its answer replaces the proposal only when it fits the
  labels schema, otherwise the proposal is kept and the note says why.
"""

from __future__ import annotations

from dataclasses import dataclass

from annotate.propose import EpisodeContext, with_steps
from annotate.signals import Params
from schemas.labels import LabelsDocument

__all__ = ["RuleLabeler", "VLMLabeler"]


@dataclass
class RuleLabeler:
    params: Params = Params()
    name: str = "rule"

    def steps(self, ctx: EpisodeContext, doc: LabelsDocument) -> tuple[LabelsDocument, list[str]]:
        return with_steps(doc, ctx, self.params), []


@dataclass
class VLMLabeler:
    base_url: str
    model: str
    api_key: str = ""
    params: Params = Params()
    timeout_s: float = 120.0
    max_images: int = 8
    name: str = "vlm"

    def steps(self, ctx: EpisodeContext, doc: LabelsDocument) -> tuple[LabelsDocument, list[str]]:
        from annotate import vlm

        proposal = with_steps(doc, ctx, self.params)
        try:
            return vlm.refine(self, ctx, proposal), []
        except vlm.VLMRejected as exc:
            return proposal, [f"{ctx.path}: VLM answer rejected, rule-based proposal kept: {exc}"]

"""Rule-based proposals as labels documents (v1): stage 1 clips, stage 2 steps.

The episode's context (task id, brief, family, object list) comes from its metadata
(``umi.session``) and the ``session.json`` attachment; nothing but ``schemas`` readers is used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from annotate.clips import brief_instruction, find_clips
from annotate.signals import Params, Signals, compute_signals
from annotate.steps import find_steps
from schemas.episode_read import Episode, read_episode, read_session_doc
from schemas.hashing import sha256_file
from schemas.labels import Clip, LabelsDocument, Provenance, Source, Step, Variants, render_sentence

__all__ = ["EpisodeContext", "load_context", "tasks_doc", "with_steps", "RULE_LABELER"]

RULE_LABELER = "heuristic:motion-cues"


@dataclass
class EpisodeContext:
    path: Path
    episode: Episode
    task_id: str
    brief: str
    family: str
    objects: list[str] = field(default_factory=list)
    _signals: Signals | None = None

    def signals(self, params: Params) -> Signals:
        if self._signals is None:
            self._signals = compute_signals(self.episode, params)
        return self._signals


def load_context(path: str | os.PathLike) -> EpisodeContext:
    path = Path(path)
    ep = read_episode(path)
    meta = ep.metadata.get("umi.session", {})
    task = read_session_doc(path).get("task", {})
    task = task if isinstance(task, dict) else {}
    objects = task.get("objects", [])
    objects = [str(o) for o in objects if isinstance(o, str) and o.strip()]
    return EpisodeContext(
        path=path,
        episode=ep,
        task_id=meta.get("task_id") or str(task.get("task_id", "")) or "unknown",
        brief=meta.get("task_brief") or str(task.get("brief", "")),
        family=meta.get("task_family") or str(task.get("family", "")),
        objects=objects,
    )


def episode_file_ref(episode_path: Path, labels_path: Path) -> str:
    """The MCAP's path relative to the sidecar's folder, or absolute when it cannot be relative."""
    try:
        return os.path.relpath(episode_path.resolve(), labels_path.parent.resolve())
    except ValueError:  # another drive on Windows
        return str(episode_path.resolve())


def tasks_doc(ctx: EpisodeContext, labels_path: Path, params: Params = Params()) -> LabelsDocument:
    """Stage 1: a labels document with the episode's clips and no steps."""
    sig = ctx.signals(params)
    instruction = brief_instruction(ctx.brief)
    source = Source(
        session_id=ctx.episode.session_id or "unknown",
        episode_file=episode_file_ref(ctx.path, labels_path),
        episode_sha256=sha256_file(ctx.path),
        task_id=ctx.task_id,
        brief=ctx.brief if ctx.brief.strip() else None,
    )
    clips = tuple(
        Clip(
            clip_id=f"c{i}",
            frame_start=c.start,
            frame_end=c.end,
            task_id=ctx.task_id,
            instruction=instruction,
            provenance=Provenance(RULE_LABELER),
        )
        for i, c in enumerate(find_clips(sig, params))
    )
    return LabelsDocument(
        episode_id=ctx.episode.episode_id,
        frame_count=ctx.episode.n_frames,
        source=source,
        clips=clips,
    )


def with_steps(
    doc: LabelsDocument, ctx: EpisodeContext, params: Params = Params()
) -> LabelsDocument:
    """Stage 2: ``doc`` with its steps replaced by rule-based steps inside each of its clips."""
    sig = ctx.signals(params)
    steps: list[Step] = []
    for clip in doc.clips:
        for sp in find_steps(
            sig, clip.frame_start, clip.frame_end, ctx.objects, ctx.family, params
        ):
            steps.append(
                Step(
                    step_id=f"s{len(steps)}",
                    clip_id=clip.clip_id,
                    frame_start=sp.start,
                    frame_end=sp.end,
                    hand=sp.hand,
                    object=sp.object,
                    primitive=sp.primitive,
                    sentence=render_sentence(sp.primitive, sp.object, sp.hand),
                    variants=Variants(),
                    provenance=Provenance(RULE_LABELER),
                )
            )
    return replace(doc, steps=tuple(steps))

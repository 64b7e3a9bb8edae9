"""Log a labels sidecar (``schemas/labels_v1.md``) on an episode's timelines.

- ``log/labels``: one TextLog entry per clip (at its first frame) and per step (at its first
  frame), so the text log lists the episode's structure in time order.
- ``labels/current_step``: a text document that changes at every step boundary: the step's
  sentence, hand / primitive / object, its clip's instruction, and the augmented variants
  (rewrites, simplified); "(unlabelled)" between steps.

Frames are episode frame indices, ranges half-open ``[frame_start, frame_end)``; a range past the
episode's frames (a sidecar made for another version of the episode) is clipped and reported.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from schemas.labels import Clip, LabelsDocument, Step
from viewer.sink import Sink

__all__ = ["log_labels", "step_markdown"]

UNLABELLED = "*(unlabelled)*"


def step_markdown(step: Step, clip: Clip | None) -> str:
    """The "current step" text of one step."""
    lines = [
        f"## {step.sentence}",
        "",
        f"step `{step.step_id}` frames [{step.frame_start}, {step.frame_end}): "
        f"hand **{step.hand}**, primitive **{step.primitive}**, object **{step.object}**",
    ]
    if clip is not None:
        lines += ["", f"clip `{clip.clip_id}` ({clip.task_id}): {clip.instruction}"]
    for name, items in (
        ("rewrites", step.variants.rewrites),
        ("simplified", step.variants.simplified),
    ):
        if items:
            lines += ["", f"**{name}** ({len(items)}):", *[f"- {v}" for v in items]]
    prov = step.provenance
    lines += ["", f"labeler `{prov.labeler}`, edited: {', '.join(prov.edited_fields) or 'none'}"]
    return "\n".join(lines) + "\n"


def log_labels(sink: Sink, doc: LabelsDocument, t_ns: np.ndarray) -> None:
    """Clips, steps and the current step of ``doc`` (already validated) into ``sink``."""
    n = int(t_ns.size)
    if doc.frame_count != n:
        sink.note(f"labels frame_count {doc.frame_count} != episode frames {n}")
    clips = {c.clip_id: c for c in doc.clips}
    entries: list[tuple[int, str, str]] = []  # (frame, level, text)
    for c in doc.clips:
        if c.frame_start >= n:
            sink.drop(f"labels clip {c.clip_id}", f"starts past the episode's {n} frames")
            continue
        entries.append(
            (
                c.frame_start,
                "INFO",
                f"clip {c.clip_id} [{c.frame_start}, {c.frame_end}) {c.task_id}: {c.instruction}",
            )
        )
    docs: list[tuple[int, str]] = []  # (frame, markdown)
    end = 0
    for s in sorted(doc.steps, key=lambda s: s.frame_start):
        a = s.frame_start
        if a >= n:
            sink.drop(f"labels step {s.step_id}", f"starts past the episode's {n} frames")
            continue
        entries.append(
            (
                a,
                "INFO",
                f"step {s.step_id} [{a}, {s.frame_end}) {s.hand} {s.primitive} {s.object}: "
                f"{s.sentence}",
            )
        )
        if a > end:
            docs.append((end, UNLABELLED))
        docs.append((a, step_markdown(s, clips.get(s.clip_id))))
        end = min(s.frame_end, n)
    if docs and end < n:
        docs.append((end, UNLABELLED))
    if not docs:
        docs.append((0, UNLABELLED))
    if entries:
        entries.sort(key=lambda e: e[0])
        f = np.array([e[0] for e in entries], dtype=np.int64)
        sink.columns(
            "log/labels",
            sink.frame_indexes(t_ns[f], f),
            rr.TextLog.columns(text=[e[2] for e in entries], level=[e[1] for e in entries]),
            len(entries),
        )
    f = np.array([d[0] for d in docs], dtype=np.int64)
    sink.columns(
        "labels/current_step",
        sink.frame_indexes(t_ns[f], f),
        rr.TextDocument.columns(
            text=[d[1] for d in docs], media_type=[rr.MediaType.MARKDOWN] * len(docs)
        ),
        len(docs),
    )

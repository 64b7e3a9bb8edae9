"""OpenAI-compatible chat completions over HTTP (``annotate.chat``, shared with the LLM
paraphraser), for step labels.

Request: ``POST {base_url}/chat/completions`` with ``model``, ``messages`` (one system message with
the vocabulary and the JSON shape; one user message with the proposed steps as JSON and the
keyframes as ``image_url`` parts, ``data:image/jpeg;base64,...``), ``temperature`` 0 and
``response_format`` ``{"type": "json_object"}``; ``Authorization: Bearer KEY`` when a key is given.
Configuration from flags or the environment: ``UMI_VLM_BASE_URL``, ``UMI_VLM_MODEL``,
``UMI_VLM_API_KEY`` (or ``OPENAI_API_KEY``).

The answer must be a JSON object ``{"steps": [{"clip_id", "frame_start", "frame_end", "hand",
"object", "primitive", "sentence"?}, ...]}`` (a fenced ```json block is accepted). It is turned into
labels steps and validated as a ``schemas.labels.LabelsDocument``; anything that does not fit
raises :class:`VLMRejected` with the reason, and the caller keeps the proposal.
"""

from __future__ import annotations

import base64
import json

import cv2

from annotate.chat import ChatError, parse_json_object
from annotate.chat import chat as _chat
from annotate.chat import config_from_env as _config
from schemas.episode_read import iter_camera_frames
from schemas.labels import HANDS, PRIMITIVES, STEP_FIELDS, LabelsDocument, render_sentence
from schemas.problems import ValidationError

__all__ = ["VLMRejected", "config_from_env", "chat", "refine", "keyframes"]


class VLMRejected(ChatError):
    """The server could not be asked, or its answer does not fit the labels schema."""


def config_from_env(base_url: str | None, model: str | None, api_key: str | None) -> dict:
    return _config(base_url, model, api_key, "UMI_VLM")


def chat(base_url: str, model: str, api_key: str, messages: list, timeout_s: float) -> str:
    """The content of the first choice's message (:func:`annotate.chat.chat`)."""
    return _chat(base_url, model, api_key, messages, timeout_s, error=VLMRejected)


def keyframes(doc: LabelsDocument, max_images: int) -> list[int]:
    """Step start frames (and the last frame of the last step), evenly thinned to ``max_images``."""
    frames = sorted({s.frame_start for s in doc.steps} | {s.frame_end - 1 for s in doc.steps[-1:]})
    if len(frames) > max_images:
        idx = [round(i * (len(frames) - 1) / (max_images - 1)) for i in range(max_images)]
        frames = [frames[i] for i in sorted(set(idx))]
    return frames


def _images(ctx, frames: list[int], width_px: int = 320) -> list[tuple[int, str]]:
    side = "right" if "right" in ctx.episode.cameras else next(iter(ctx.episode.cameras), None)
    if side is None or not frames:
        return []
    out = []
    for k, img in iter_camera_frames(ctx.path, side, ctx.episode.t_ns, frames, color="rgb"):
        h, w = img.shape[:2]
        small = cv2.resize(img, (width_px, max(1, round(h * width_px / w))))
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
        if ok:
            out.append((k, base64.b64encode(jpg.tobytes()).decode("ascii")))
    return out


_SYSTEM = (
    "You label robot demonstration videos recorded with handheld grippers. Given the proposed "
    "fine-grained steps of an episode and keyframes, correct them. Reply with one JSON object "
    '{"steps": [{"clip_id": str, "frame_start": int, "frame_end": int, "hand": str, '
    '"object": str, "primitive": str, "sentence": str}]}. Frame ranges are half-open '
    "[frame_start, frame_end), inside their clip, not overlapping. primitive is one of: "
    + ", ".join(PRIMITIVES)
    + ". hand is one of: "
    + ", ".join(HANDS)
    + '. object is a short noun phrase from the task, or "unknown". sentence follows the style '
    '"Pick up the red cup using the right hand."'
)


def _parse(content: str) -> dict:
    doc = parse_json_object(content, VLMRejected)
    if not isinstance(doc.get("steps"), list):
        raise VLMRejected('answer is not an object with a "steps" list')
    return doc


def refine(labeler, ctx, proposal: LabelsDocument) -> LabelsDocument:
    """The proposal with the VLM's steps, or :class:`VLMRejected`."""
    if not labeler.base_url or not labeler.model:
        raise VLMRejected("no base URL or model (flags or UMI_VLM_BASE_URL / UMI_VLM_MODEL)")
    frames = keyframes(proposal, labeler.max_images) if proposal.steps else []
    parts: list[dict] = [
        {
            "type": "text",
            "text": json.dumps(
                {
                    "episode_id": proposal.episode_id,
                    "frame_count": proposal.frame_count,
                    "task_brief": ctx.brief,
                    "objects": ctx.objects,
                    "clips": [
                        {
                            k: c.to_json()[k]
                            for k in ("clip_id", "frame_start", "frame_end", "instruction")
                        }
                        for c in proposal.clips
                    ],
                    "proposed_steps": [
                        {k: s.to_json()[k] for k in STEP_FIELDS if k != "variants"}
                        for s in proposal.steps
                    ],
                    "keyframes": frames,
                }
            ),
        }
    ]
    for k, b64 in _images(ctx, frames):
        parts.append({"type": "text", "text": f"frame {k}:"})
        parts.append({"type": "image_url", "image_url": {"url": f"data:image/jpeg;base64,{b64}"}})
    content = chat(
        labeler.base_url,
        labeler.model,
        labeler.api_key,
        [{"role": "system", "content": _SYSTEM}, {"role": "user", "content": parts}],
        labeler.timeout_s,
    )
    answer = _parse(content)
    steps = []
    for i, s in enumerate(answer["steps"]):
        if not isinstance(s, dict):
            raise VLMRejected(f"steps[{i}] is not an object")
        step = {
            k: s.get(k)
            for k in ("clip_id", "frame_start", "frame_end", "hand", "object", "primitive")
        }
        sentence = s.get("sentence")
        if not (isinstance(sentence, str) and sentence.strip()):
            try:
                sentence = render_sentence(
                    str(step["primitive"]), str(step["object"] or ""), str(step["hand"])
                )
            except ValueError:
                sentence = ""  # the schema check below names the bad field
        step.update(
            step_id=f"s{i}",
            sentence=sentence,
            variants={"rewrites": [], "simplified": []},
            provenance={"labeler": f"vlm:{labeler.model}", "edited_fields": []},
        )
        steps.append(step)
    try:
        # Checked as JSON, like a sidecar read from disk: the answer may hold any types.
        return LabelsDocument.from_json({**proposal.to_json(), "steps": steps}, "VLM answer")
    except ValidationError as exc:
        problems = exc.problems
        shown = "; ".join(f"{p.where} {p.field}: {p.message}" for p in problems[:5])
        more = f" (+{len(problems) - 5} more)" if len(problems) > 5 else ""
        raise VLMRejected(f"does not fit labels v1: {shown}{more}") from None

"""Human review: a line-oriented review file per episode, keyframe thumbnails, strict import.

Why a line format and not JSON: one record per line, so a person edits in any text editor, diffs
are small, and every error names the file, the line and the field without a line-tracking JSON
parser. Format (``REVIEW_VERSION``), ``|``-separated columns, ``#`` starts a comment line:

```
review | 1 | EPISODE_ID | FRAME_COUNT | LABELS_PATH (relative to this file)
clip | CLIP_ID | FRAME_START | FRAME_END | TASK_ID | INSTRUCTION
step | STEP_ID | CLIP_ID | FRAME_START | FRAME_END | PRIMITIVE | HAND | OBJECT | SENTENCE
```

Frames are episode frame indices, half-open ``[FRAME_START, FRAME_END)``. Delete a line to delete
a record; add a line with a new id to add one. Thumbnails: ``EPISODE_ID.review/`` next to the file,
``f{frame:06d}.jpg`` at each step's first and last frame (named in a comment above each step).

Import checks, all at once: the header, column counts, integers, ranges inside the episode, unique
ids, clips that do not overlap, steps inside a known clip that tile it (no overlaps, no gaps), a
known primitive and hand, non-empty object and texts. It then compares each record with the sidecar
and records the fields a person changed in ``provenance.edited_fields`` (added to those already
there), marks new records ``labeler: human``, re-renders a sentence left as it was when the
primitive, object or hand changed, and drops variants made for a label that changed.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2

from schemas.atomic import write_bytes_atomic, write_text_atomic
from schemas.episode_read import iter_camera_frames, read_episode
from schemas.labels import (
    HANDS,
    HUMAN,
    PRIMITIVES,
    Clip,
    LabelsDocument,
    Provenance,
    Step,
    Variants,
    load_labels,
    render_sentence,
)
from schemas.problems import Problem, ValidationError

__all__ = ["REVIEW_VERSION", "export_review", "import_review"]

REVIEW_VERSION = "1"
_CLIP_COLS = ("kind", "clip_id", "frame_start", "frame_end", "task_id", "instruction")
_STEP_COLS = (
    "kind",
    "step_id",
    "clip_id",
    "frame_start",
    "frame_end",
    "primitive",
    "hand",
    "object",
    "sentence",
)
THUMB_WIDTH_PX = 240


def _clean(text: str) -> str:
    return " ".join(str(text).replace("|", "/").split())


def export_review(episode: Path, labels_path: Path, out_dir: Path, thumbnails: bool = True) -> Path:
    """Write ``out_dir/EPISODE_ID.review.txt`` (and thumbnails); returns the review file."""
    doc = load_labels(labels_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    eid = doc.episode_id
    review = out_dir / f"{eid}.review.txt"
    thumbs = out_dir / f"{eid}.review"
    frames = sorted({k for s in doc.steps for k in (s.frame_start, s.frame_end - 1)})
    rel = os.path.relpath(labels_path.resolve(), out_dir.resolve())
    lines = [
        f"# Review of {eid}: edit fields, delete or add lines; frames are half-open [start, end).",
        f"# primitives: {', '.join(PRIMITIVES)}; hands: {', '.join(HANDS)}",
        f"# thumbnails: {thumbs.name}/f<frame>.jpg",
        f"review | {REVIEW_VERSION} | {eid} | {doc.frame_count} | {rel}",
        "# clip | clip_id | frame_start | frame_end | task_id | instruction",
    ]
    for c in doc.clips:
        lines.append(
            f"clip | {c.clip_id} | {c.frame_start} | {c.frame_end} | "
            f"{_clean(c.task_id)} | {_clean(c.instruction)}"
        )
    lines.append(
        "# step | step_id | clip_id | frame_start | frame_end | primitive | hand | object | sentence"
    )
    for s in doc.steps:
        lines.append(f"# {thumbs.name}/f{s.frame_start:06d}.jpg .. f{s.frame_end - 1:06d}.jpg")
        lines.append(
            f"step | {s.step_id} | {s.clip_id} | {s.frame_start} | {s.frame_end} | "
            f"{s.primitive} | {s.hand} | {_clean(s.object)} | {_clean(s.sentence)}"
        )
    write_text_atomic(review, "\n".join(lines) + "\n")
    if thumbnails and frames:
        thumbs.mkdir(exist_ok=True)
        ep = read_episode(episode)
        side = "right" if "right" in ep.cameras else next(iter(ep.cameras), None)
        if side is not None:
            for k, img in iter_camera_frames(episode, side, ep.t_ns, frames, color="rgb"):
                h, w = img.shape[:2]
                small = cv2.resize(img, (THUMB_WIDTH_PX, max(1, round(h * THUMB_WIDTH_PX / w))))
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
                if ok:
                    write_bytes_atomic(thumbs / f"f{k:06d}.jpg", jpg.tobytes())
    return review


def _parse(review: Path) -> tuple[dict, list[dict], list[dict], list[Problem]]:
    file = str(review)
    problems: list[Problem] = []
    header: dict = {}
    clips: list[dict] = []
    steps: list[dict] = []
    try:
        text = review.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValidationError([Problem(file, "", "", f"cannot read: {exc}")]) from None
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = [c.strip() for c in line.split("|")]
        kind = cols[0]
        where = f"line {n}"
        if kind == "review":
            if len(cols) != 5:
                problems.append(Problem(file, where, "review", "expected 5 columns"))
                continue
            header = {
                "version": cols[1],
                "episode_id": cols[2],
                "frame_count": cols[3],
                "labels": cols[4],
                "line": n,
            }
            continue
        names = {"clip": _CLIP_COLS, "step": _STEP_COLS}.get(kind)
        if names is None:
            problems.append(Problem(file, where, "kind", f"unknown record {kind!r} (clip or step)"))
            continue
        if len(cols) < len(names):
            problems.append(
                Problem(
                    file,
                    where,
                    names[len(cols)],
                    f"missing column(s): expected "
                    f"{len(names)} columns ({' | '.join(names)}), got {len(cols)}",
                )
            )
            continue
        # The last column is free text and may hold a '|'.
        cols = cols[: len(names) - 1] + [" | ".join(cols[len(names) - 1 :])]
        rec: dict[str, Any] = dict(zip(names, cols, strict=True))
        rec["line"] = n
        bad = False
        for f in ("frame_start", "frame_end"):
            try:
                rec[f] = int(rec[f])
            except ValueError:
                problems.append(Problem(file, where, f, f"{rec[f]!r} is not a frame number"))
                bad = True
        for f, v in rec.items():
            if isinstance(v, str) and not v.strip():
                problems.append(Problem(file, where, f, "empty text"))
                bad = True
        if kind == "step":
            if rec["primitive"] not in PRIMITIVES:
                problems.append(
                    Problem(
                        file,
                        where,
                        "primitive",
                        f"unknown primitive "
                        f"{rec['primitive']!r}; expected one of: {', '.join(PRIMITIVES)}",
                    )
                )
                bad = True
            if rec["hand"] not in HANDS:
                problems.append(
                    Problem(
                        file,
                        where,
                        "hand",
                        f"unknown hand {rec['hand']!r}; expected one of: {', '.join(HANDS)}",
                    )
                )
                bad = True
        if not bad or kind == "clip":
            (clips if kind == "clip" else steps).append({**rec, "_bad": bad})
    if not header:
        problems.append(Problem(file, "line 1", "review", "no 'review | 1 | ...' header line"))
    elif header["version"] != REVIEW_VERSION:
        problems.append(
            Problem(
                file,
                f"line {header['line']}",
                "version",
                f"review format {header['version']!r}, expected {REVIEW_VERSION}",
            )
        )
    return header, clips, steps, problems


def _check(file: str, frame_count: int, clips: list[dict], steps: list[dict]) -> list[Problem]:
    problems = []
    for _kind, recs, key in (("clip", clips, "clip_id"), ("step", steps, "step_id")):
        seen: dict[str, int] = {}
        for r in recs:
            where = f"line {r['line']}"
            if r[key] in seen:
                problems.append(
                    Problem(
                        file,
                        where,
                        key,
                        f"duplicate {key} {r[key]!r} (first on line {seen[r[key]]})",
                    )
                )
            seen.setdefault(r[key], r["line"])
            if r.get("_bad"):
                continue
            a, b = r["frame_start"], r["frame_end"]
            if a < 0 or a >= frame_count:
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_start",
                        f"frame {a} is out of range 0..{frame_count - 1}",
                    )
                )
            if b > frame_count:
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_end",
                        f"frame_end {b} is past the episode's {frame_count} frames",
                    )
                )
            if b <= a:
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_end",
                        f"empty range: frame_end {b} must be greater than frame_start {a}",
                    )
                )
    good_clips = sorted((c for c in clips if not c.get("_bad")), key=lambda c: c["frame_start"])
    for x, y in zip(good_clips, good_clips[1:], strict=False):
        if y["frame_start"] < x["frame_end"]:
            problems.append(
                Problem(
                    file,
                    f"line {y['line']}",
                    "frame_start",
                    f"clip {y['clip_id']!r} overlaps clip {x['clip_id']!r} (line {x['line']})",
                )
            )
    by_id = {c["clip_id"]: c for c in good_clips}
    for cid, clip in by_id.items():
        mine = sorted((s for s in steps if s["clip_id"] == cid), key=lambda s: s["frame_start"])
        cursor, prev = clip["frame_start"], None
        for s in mine:
            where = f"line {s['line']}"
            if s["frame_start"] < cursor and prev is not None:
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_start",
                        f"step {s['step_id']!r} "
                        f"overlaps step {prev['step_id']!r} (line {prev['line']})",
                    )
                )
            elif s["frame_start"] > cursor:
                what = (
                    f"after step {prev['step_id']!r}" if prev else f"at the start of clip {cid!r}"
                )
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_start",
                        f"gap: frames {cursor}..{s['frame_start'] - 1} are unlabelled {what}",
                    )
                )
            if s["frame_start"] < clip["frame_start"] or s["frame_end"] > clip["frame_end"]:
                problems.append(
                    Problem(
                        file,
                        where,
                        "frame_end",
                        f"step [{s['frame_start']}, "
                        f"{s['frame_end']}) is outside clip {cid!r} "
                        f"[{clip['frame_start']}, {clip['frame_end']})",
                    )
                )
            cursor, prev = max(cursor, s["frame_end"]), s
        if mine and cursor < clip["frame_end"]:
            problems.append(
                Problem(
                    file,
                    f"line {mine[-1]['line']}",
                    "frame_end",
                    f"gap: frames "
                    f"{cursor}..{clip['frame_end'] - 1} at the end of clip {cid!r} "
                    "are unlabelled",
                )
            )
    for s in steps:
        if s["clip_id"] not in by_id and s["clip_id"] not in {c["clip_id"] for c in clips}:
            problems.append(
                Problem(file, f"line {s['line']}", "clip_id", f"unknown clip_id {s['clip_id']!r}")
            )
    return problems


def import_review(review: Path, reviewer: str | None = None) -> tuple[Path, LabelsDocument, int]:
    """Validate a review file and apply it to its sidecar; returns (sidecar, doc, records edited).

    Raises :class:`ValidationError` listing every problem (nothing is written then).
    """
    from annotate.sidecar import write_labels

    review = Path(review)
    file = str(review)
    header, clips, steps, problems = _parse(review)
    if not header:
        raise ValidationError(problems)
    labels_path = (review.parent / header["labels"]).resolve()
    if not labels_path.exists():
        raise ValidationError(
            problems
            + [
                Problem(
                    file, f"line {header['line']}", "labels", f"sidecar {labels_path} not found"
                )
            ]
        )
    doc = load_labels(labels_path)
    if header["episode_id"] != doc.episode_id:
        problems.append(
            Problem(
                file,
                f"line {header['line']}",
                "episode_id",
                f"review of {header['episode_id']!r} but the sidecar is {doc.episode_id!r}",
            )
        )
    problems += _check(file, doc.frame_count, clips, steps)
    if problems:
        raise ValidationError(problems)
    old_clips = {c.clip_id: c for c in doc.clips}
    old_steps = {s.step_id: s for s in doc.steps}
    edited_records = 0
    new_clips: list[Clip] = []
    for r in clips:
        old = old_clips.get(r["clip_id"])
        rec = {k: r[k] for k in ("clip_id", "frame_start", "frame_end", "task_id", "instruction")}
        if old is None:
            fields = [k for k in rec if k != "clip_id"]
            clip = Clip(**rec, provenance=_reviewed(None, fields, reviewer))
        else:
            old_rec = old.to_json()
            fields = [
                k for k in rec if k != "clip_id" and _clean(str(old_rec[k])) != _clean(rec[k])
            ]
            for k in ("task_id", "instruction"):
                if k not in fields:
                    rec[k] = old_rec[k]  # keep the exact text when only the export cleaned it
            clip = replace(old, **rec, provenance=_reviewed(old.provenance, fields, reviewer))
        edited_records += bool(fields)
        new_clips.append(clip)
    new_steps: list[Step] = []
    for r in sorted(steps, key=lambda s: s["frame_start"]):
        old_step = old_steps.get(r["step_id"])
        rec = {k: r[k] for k in _STEP_COLS[1:]}
        if old_step is None:
            fields = [k for k in rec if k != "step_id"]
            variants = Variants()
            prov = _reviewed(None, fields, reviewer)
            new_steps.append(Step(**rec, variants=variants, provenance=prov))
        else:
            old_rec = old_step.to_json()
            fields = [
                k for k in rec if k != "step_id" and _clean(str(old_rec[k])) != _clean(rec[k])
            ]
            if "sentence" not in fields:
                rec["sentence"] = old_step.sentence
                if {"primitive", "object", "hand"} & set(fields):
                    rec["sentence"] = render_sentence(rec["primitive"], rec["object"], rec["hand"])
            if "object" not in fields:
                rec["object"] = old_step.object
            label_changed = {"primitive", "object", "hand", "sentence"} & set(fields)
            variants = Variants() if label_changed else old_step.variants
            prov = _reviewed(old_step.provenance, fields, reviewer)
            new_steps.append(replace(old_step, **rec, variants=variants, provenance=prov))
        edited_records += bool(fields)
    removed = (set(old_clips) - {c["clip_id"] for c in clips}) | (
        set(old_steps) - {s["step_id"] for s in steps}
    )
    doc = replace(doc, clips=tuple(new_clips), steps=tuple(new_steps))
    write_labels(labels_path, doc)
    return labels_path, doc, edited_records + len(removed)


def _reviewed(old: Provenance | None, fields: list[str], reviewer: str | None) -> Provenance:
    """The provenance after review: ``fields`` added to the edited ones, the reviewer named.

    A new record (no old provenance) is a person's: labeler ``human``.
    """
    prov = old or Provenance(HUMAN)
    return replace(
        prov,
        edited_fields=tuple(sorted(set(prov.edited_fields) | set(fields))),
        reviewer=reviewer or prov.reviewer,
    )

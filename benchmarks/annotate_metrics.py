"""Scoring labels against a simulated session's ground truth (used by benchmarks/annotate.py and tests).

Truth times (``truth.json`` ``clips`` / ``steps``, host clock) map to episode frames with
``np.searchsorted`` on ``Episode.t_ns``; a truth range is the half-open frame range it covers.
- ``clip_iou``: per truth clip (its part inside an episode), the IoU with the predicted clip that
  overlaps it most (0 when none), averaged.
- ``boundary_f1``: step boundaries (starts and ends) strictly inside an episode, matched one to one
  within +-``tol`` frames, pooled over episodes.
- ``primitive_acc`` / ``hand_acc``: over the frames of truth steps, the share whose predicted step has
  the same primitive / hand (a frame without a predicted step counts as wrong).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:  # loaded by file path, before the repository may be on sys.path
    from schemas.labels import LabelsDocument


def truth_ranges(truth: dict, t_ns: np.ndarray) -> tuple[list, list]:
    n = t_ns.size
    clips, steps = [], []
    for c in truth["clips"]:
        a, b = (int(x) for x in np.searchsorted(t_ns, [c["t_start_ns"], c["t_end_ns"]]))
        if b > a and a < n:
            clips.append((a, min(b, n)))
    for s in truth["steps"]:
        a, b = (int(x) for x in np.searchsorted(t_ns, [s["t_start_ns"], s["t_end_ns"]]))
        if b > a and a < n:
            steps.append((a, min(b, n), s["primitive"], s["hand"]))
    return clips, steps


def _match(truth_b: list[int], pred_b: list[int], tol: int) -> int:
    used, hits = set(), 0
    for t in sorted(truth_b):
        best = None
        for j, p in enumerate(pred_b):
            if (
                j not in used
                and abs(p - t) <= tol
                and (best is None or abs(p - t) < abs(pred_b[best] - t))
            ):
                best = j
        if best is not None:
            used.add(best)
            hits += 1
    return hits


class Scorer:
    def __init__(self, tol: int = 5):
        self.tol = tol
        self.ious: list[float] = []
        self.tp = self.n_true = self.n_pred = 0
        self.frames = self.prim_ok = self.hand_ok = 0
        self.confusion: dict[tuple[str, str], int] = {}

    def add(self, truth: dict, t_ns: np.ndarray, doc: LabelsDocument) -> None:
        n = t_ns.size
        t_clips, t_steps = truth_ranges(truth, t_ns)
        p_clips = [(c.frame_start, c.frame_end) for c in doc.clips]
        for a, b in t_clips:
            best = 0.0
            for c, d in p_clips:
                inter = max(0, min(b, d) - max(a, c))
                if inter:
                    best = max(best, inter / (max(b, d) - min(a, c)))
            self.ious.append(best)
        tb = sorted({x for a, b, _, _ in t_steps for x in (a, b) if 0 < x < n})
        pb = sorted({x for s in doc.steps for x in (s.frame_start, s.frame_end) if 0 < x < n})
        self.tp += _match(tb, pb, self.tol)
        self.n_true += len(tb)
        self.n_pred += len(pb)
        prim = np.full(n, "", dtype=object)
        hand = np.full(n, "", dtype=object)
        for s in doc.steps:
            prim[s.frame_start : s.frame_end] = s.primitive
            hand[s.frame_start : s.frame_end] = s.hand
        for a, b, p, h in t_steps:
            self.frames += b - a
            self.prim_ok += int((prim[a:b] == p).sum())
            self.hand_ok += int((hand[a:b] == h).sum())
            for q in prim[a:b]:
                self.confusion[(p, q or "-")] = self.confusion.get((p, q or "-"), 0) + 1

    def result(self) -> dict:
        prec = self.tp / self.n_pred if self.n_pred else 0.0
        rec = self.tp / self.n_true if self.n_true else 0.0
        return {
            "clip_iou": float(np.mean(self.ious)) if self.ious else 0.0,
            "boundary_f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0,
            "boundary_precision": prec,
            "boundary_recall": rec,
            "primitive_acc": self.prim_ok / self.frames if self.frames else 0.0,
            "hand_acc": self.hand_ok / self.frames if self.frames else 0.0,
            "truth_clips": len(self.ious),
            "truth_boundaries": self.n_true,
        }

    def confusion_table(self) -> dict[str, dict[str, int]]:
        """Frames per truth primitive and predicted primitive (``-``: no predicted step)."""
        out: dict[str, dict[str, int]] = {}
        for (t, p), k in sorted(self.confusion.items()):
            out.setdefault(t, {})[p] = k
        return out


def load_truth(session_dir: Path) -> dict:
    return json.loads((Path(session_dir) / "ground_truth" / "truth.json").read_text())


# ---- trivial baselines: each scores one figure; the labeller must beat each by a margin ----

BASELINES = {
    "clip_iou": "the whole START..STOP episode as one clip",
    "boundary_f1": "steps split only where a gripper starts or stops opening or closing",
    "primitive_acc": "every frame the most common primitive of the level's truth",
    "hand_acc": "every frame the hand that moves faster (activity, annotate.signals)",
}


class Span(NamedTuple):
    """What the scorer reads of a clip or step (a NamedTuple: this file is loaded by path)."""

    frame_start: int
    frame_end: int
    primitive: str = ""
    hand: str = ""


class Doc(NamedTuple):
    clips: tuple[Span, ...]
    steps: tuple[Span, ...]


def most_common_primitive(episodes: list[tuple[dict, np.ndarray]]) -> str:
    """The primitive covering most truth step frames over ``(truth, t_ns)`` episodes."""
    frames: dict[str, int] = {}
    for truth, t_ns in episodes:
        for a, b, p, _ in truth_ranges(truth, t_ns)[1]:
            frames[p] = frames.get(p, 0) + b - a
    return max(sorted(frames), key=lambda p: frames[p]) if frames else "other"


def baseline_docs(sig, common_primitive: str) -> dict[str, Doc]:
    """One document per baseline for an episode's ``annotate.signals.Signals``."""
    from annotate.motion import gripper_actions
    from annotate.signals import Params

    n = sig.n
    whole = (Span(0, n),)
    cuts = sorted(
        {0, n}
        | {
            x
            for arm in sig.arms.values()
            for g in gripper_actions(sig, arm, 0, n, Params())
            for x in (g.start, g.end)
        }
    )
    grip_steps = tuple(Span(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=False) if b > a)
    sides = sorted(sig.arms)
    act = np.stack([sig.arms[s].activity_mps for s in sides])
    faster = np.asarray(sides, dtype=object)[np.argmax(act, axis=0)]
    hand_steps, start = [], 0
    for t in range(1, n + 1):
        if t == n or faster[t] != faster[start]:
            hand_steps.append(Span(start, t, hand=str(faster[start])))
            start = t
    return {
        "clip_iou": Doc(whole, ()),
        "boundary_f1": Doc(whole, grip_steps),
        "primitive_acc": Doc(whole, (Span(0, n, primitive=common_primitive),)),
        "hand_acc": Doc(whole, tuple(hand_steps)),
    }


# ---- near-duplicate detection on a labelled set of same-task groups ----

PARAPHRASES = Path(__file__).resolve().parents[1] / "tests" / "data" / "instruction_paraphrases.tsv"
# Held-out paraphrase sets in the order they were written; each was scored once and then
# examined while the rules were reworked, except the last: the held-out figure.
HELDOUT_SETS = tuple(
    PARAPHRASES.with_name(f"instruction_paraphrases_heldout{k}.tsv") for k in ("", 2, 3, 4, 5)
)


def load_groups(libero_tsv: Path, *paraphrases: Path) -> list[tuple[str, str]]:
    """(group, text) for every LIBERO instruction (one group per distinct normalised text, joined
    with the groups that ``paraphrases`` names) and every paraphrase; distinct texts only."""
    from annotate.dedup import read_instructions
    from annotate.textsim import normalize

    parent: dict[str, str] = {}
    texts: dict[str, str] = {}

    def root(n: str) -> str:
        while parent.setdefault(n, n) != n:
            n = parent[n]
        return n

    for it in read_instructions(libero_tsv):
        texts.setdefault(normalize(it.text), it.text)
        root(normalize(it.text))
    lines = [x for p in paraphrases or (PARAPHRASES,) for x in p.read_text("utf-8").splitlines()]
    for line in lines:
        if line.strip() and not line.startswith(("#", "task\t")):
            task, text, _origin = line.split("\t")
            a, b = normalize(task), normalize(text)
            texts.setdefault(a, task)
            texts.setdefault(b, text)
            parent[root(b)] = root(a)
    return sorted((root(n), texts[n]) for n in texts)


def pair_scores(matcher, groups: list[tuple[str, str]], focus: set[str] | None = None) -> dict:
    """Every pair of texts (with ``focus``: pairs with a text of it): precision and recall of
    ``matcher`` for "same group"; merges across groups listed."""
    import itertools

    matcher.prepare([t for _, t in groups])
    tp = fp = fn = 0
    merges, misses = [], []
    pairs = [
        p
        for p in itertools.combinations(groups, 2)
        if focus is None or p[0][1] in focus or p[1][1] in focus
    ]
    for (ga, a), (gb, b) in pairs:
        m = matcher.match(a, b)
        same = ga == gb
        if m.near and same:
            tp += 1
        elif m.near:
            fp += 1
            merges.append({"a": a, "b": b, "score": round(m.score, 4), "method": m.method})
        elif same:
            fn += 1
            misses.append({"a": a, "b": b, "score": round(m.score, 4), "why_not": m.why_not})
    return {
        "texts": len(groups),
        "groups": len({g for g, _ in groups}),
        "positive_pairs": tp + fn,
        "negative_pairs": len(pairs) - tp - fn,
        "precision": round(tp / (tp + fp), 4) if tp + fp else 1.0,
        "recall": round(tp / (tp + fn), 4) if tp + fn else 1.0,
        "merges_across_tasks": fp,
        "merges": merges,
        "misses": misses,
    }


def split_halves(matcher, groups: list[tuple[str, str]]) -> dict:
    """Each group's texts alternately to train and test; ``dedup`` with ``matcher``: recall =
    test texts removed of those whose group has a train text; wrong = removed by another group's."""
    from annotate.dedup import Item, dedup

    by_group: dict[str, list[str]] = {}
    for g, t in groups:
        by_group.setdefault(g, []).append(t)
    train, test, group_of = [], [], {}
    for g, ts in by_group.items():
        for k, t in enumerate(ts):
            (train if k % 2 == 0 else test).append(Item(f"{g}#{k}", t, g))
            group_of[f"{g}#{k}"] = g
    result = dedup(train, test, matcher=matcher, within_test=False)
    train_groups = {group_of[i.key] for i in train}
    should = [i for i in test if group_of[i.key] in train_groups]
    removed_ok = sum(1 for r in result.removed if group_of[r.item.key] == group_of[r.match.key])
    wrong = [r.as_dict() for r in result.removed if group_of[r.item.key] != group_of[r.match.key]]
    return {
        "train": len(train),
        "test": len(test),
        "test_with_same_task_in_train": len(should),
        "removed": len(result.removed),
        "recall": round(removed_ok / len(should), 4) if should else 1.0,
        "removed_by_another_task": len(wrong),
        "wrong": wrong,
    }

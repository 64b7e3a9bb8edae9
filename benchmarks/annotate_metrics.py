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
from typing import TYPE_CHECKING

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


def load_truth(session_dir: Path) -> dict:
    return json.loads((Path(session_dir) / "ground_truth" / "truth.json").read_text())

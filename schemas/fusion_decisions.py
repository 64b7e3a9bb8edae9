"""What pose fusion decided about each raw tracker sample: the codes ingest records and the viewer
and QC read back (``mcap_episode_v1.md``, topic ``/{side}_tracker/fusion``, format 1.1).

A rule two stages need lives here once: ``umi_ingest.fusion`` gives samples these flags, the
episode MCAP stores them, ``umi view`` colours raw samples by them and curate counts them, so no
stage re-guesses the fusion's decisions with thresholds of its own.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

import numpy as np

__all__ = ["Reject", "Decision", "decisions", "reason_names"]


class Reject(IntFlag):
    """Why a sample was not used (flags: a sample can fail both gates). 0 means accepted."""

    UNTRUSTED = 1  # not (Running_OK and valid and connected), or not a finite rigid pose
    POSITION_GATE = 2  # its position is too far from the prediction (Mahalanobis gate)
    ORIENTATION_GATE = 4  # its orientation is too far from the prediction (flips, jumps)
    SHORT_TRACK = 8  # part of a track too short to trust: unconfirmed, or a brief solver jump
    SPIN = 16  # the orientation steps by a constant angle per update, whatever the interval
    DUPLICATE_CONFLICT = 32  # rows sharing a stamp that contradict each other beyond any noise


class Decision(IntEnum):
    ACCEPTED = 0
    REJECTED = 1  # trusted, but the fusion did not believe it (a Reject flag other than UNTRUSTED)
    UNTRUSTED = 2  # OpenVR did not vouch for it, or it is no rigid pose


def decisions(reason: np.ndarray) -> np.ndarray:
    """Per sample, its :class:`Decision` (int8) from its :class:`Reject` flags."""
    reason = np.asarray(reason, dtype=np.int64)
    out = np.where(reason == 0, Decision.ACCEPTED, Decision.REJECTED).astype(np.int8)
    out[(reason & Reject.UNTRUSTED) != 0] = Decision.UNTRUSTED
    return out


def reason_names(reason: int) -> str:
    """``"position_gate+orientation_gate"``; ``"accepted"`` for 0."""
    names = [str(f.name).lower() for f in Reject if reason & f]
    return "+".join(names) if names else "accepted"

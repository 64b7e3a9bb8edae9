"""Raw tracker log rows -> samples the fusion can take: sorted by time, one per stamp, trusted or not.

Real OpenVR logs hold duplicated stamps (a pose polled twice, or a coarse clock) and rows out of
order (a poll stamped late); readers keep both (schemas.raw_logs) and this module settles them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.poses import is_rotation
from schemas.raw_logs import TrackerLog

__all__ = ["CleanReport", "clean_samples", "SAME_STAMP_NS"]

# Logs print floats with 9 significant digits: rows equal to that are the same reading.
_SAME_ROW_ATOL = 1e-9
# Distinct trusted rows that share a stamp are kept this far apart, in arrival order: the fusion
# (fuse._same_stamp_noise) takes samples this close as readings of one instant. No clock that
# stamps poses resolves a nanosecond, so a real interval is never this short.
SAME_STAMP_NS = 1


@dataclass(frozen=True, eq=False)
class CleanReport:
    """What :func:`clean_samples` did to a log."""

    n_rows: int
    n_samples: int  # kept, one per distinct stamp
    n_trusted: int
    n_out_of_order: int  # rows whose stamp is below the previous row's (the sort fixes them)
    n_duplicate_identical: int  # repeated rows (same stamp, same content) dropped
    n_duplicate_conflicting: int  # rows dropped because other, different rows had their stamp
    n_duplicate_kept: int  # distinct trusted rows sharing a stamp, kept SAME_STAMP_NS apart
    source_row: np.ndarray  # (n_samples,) row of the log behind each sample

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "source_row"}


def _rows_equal(T: np.ndarray, flags: np.ndarray, a: int, b: int) -> bool:
    same_pose = np.allclose(T[a], T[b], rtol=0.0, atol=_SAME_ROW_ATOL, equal_nan=True)
    return bool(same_pose and (flags[a] == flags[b]).all())


def clean_samples(log: TrackerLog) -> tuple[np.ndarray, np.ndarray, np.ndarray, CleanReport]:
    """Sort a tracker log by time and keep one sample per stamp: ``(t_ns, T, trusted, report)``.

    - Sorted by ``host_time_ns``, stable, so rows logged out of order take their place by stamp.
    - Rows sharing a stamp: exact repeats collapse to one (a pose read twice). If the rest
      disagree, the untrusted ones are dropped (unless none is trusted: then the first is kept);
      several trusted rows are all kept, in arrival order, ``SAME_STAMP_NS`` apart: at kHz rates
      a coarse clock gives 5 % of rows a neighbour's stamp, too much to lose. The fusion weighs
      them as readings of one instant and rejects a group that contradicts itself.
    - ``trusted`` = Running_OK and pose_valid and connected and a finite rigid transform.
    """
    n = len(log)
    flags = np.column_stack([log.pose_valid, log.connected, log.tracking_result]).astype(np.int64)
    finite = np.isfinite(log.T).all(axis=(1, 2))
    rigid = finite.copy()
    rigid[finite] = is_rotation(log.T[finite, :3, :3], tol=1e-4)
    trusted_rows = log.trustworthy & rigid

    order = np.argsort(log.host_time_ns, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(log.host_time_ns[order]) != 0])
    ends = np.r_[starts[1:], n]
    keep = np.ones(n, dtype=bool)  # over sorted positions
    n_identical = n_conflicting = 0
    spaced = np.zeros(n, dtype=np.int64)  # over sorted positions: ns added to the stamp
    shared = ends - starts > 1
    for s, e in zip(starts[shared].tolist(), ends[shared].tolist(), strict=True):
        distinct: list[int] = []  # sorted positions of the group's distinct rows
        for p in range(s, e):
            if any(_rows_equal(log.T, flags, order[p], order[d]) for d in distinct):
                keep[p] = False
                n_identical += 1
            else:
                distinct.append(p)
        if len(distinct) < 2:
            continue
        good = [p for p in distinct if trusted_rows[order[p]]]
        chosen = good if good else distinct[:1]
        spaced[chosen] = np.arange(len(chosen)) * SAME_STAMP_NS
        for p in distinct:
            if p not in chosen:
                keep[p] = False
                n_conflicting += 1
    source = order[keep]
    t_ns = log.host_time_ns[source] + spaced[keep]
    if len(t_ns) > 1 and not (np.diff(t_ns) > 0).all():
        raise ValueError(f"{log.file}: stamps {SAME_STAMP_NS} ns apart collide with a spaced group")
    report = CleanReport(
        n_rows=n,
        n_samples=len(source),
        n_trusted=int(trusted_rows[source].sum()),
        n_out_of_order=int(log.n_out_of_order),
        n_duplicate_identical=n_identical,
        n_duplicate_conflicting=n_conflicting,
        n_duplicate_kept=int((spaced[keep] > 0).sum()),
        source_row=source,
    )
    return t_ns, log.T[source], trusted_rows[source], report

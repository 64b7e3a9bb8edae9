"""Checks of a session directory's CSV files against session.json, and across files.

Step 4 of the validation order in :mod:`schemas.session` (:func:`~schemas.session.validate_session_dir`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from schemas import raw_logs
from schemas.problems import Problem
from schemas.session_checks import _GRIPPER_ROLE_SIDE, _is_num, _is_safe_relpath, _items, _str

# Encoder widths beyond the mechanical range by more than this are a unit or scale error.
ENCODER_RANGE_SLACK_M = 0.01


class _CsvChecks:
    def __init__(self, doc: dict[str, Any], session_dir: Path):
        self.doc, self.dir = doc, session_dir
        self.problems: list[Problem] = []
        self.camera_span: dict[str, tuple[str, int, int]] = {}  # side -> (name, t0, t1)

    def path(self, rel: Any) -> Path | None:
        if isinstance(rel, str) and _is_safe_relpath(rel) and (self.dir / rel).is_file():
            return self.dir / rel
        return None  # already reported by the semantic checks

    def add(self, file: Path, message: str, line: int | None = None, field: str = "") -> None:
        self.problems.append(Problem(str(file), f"line {line}" if line else "", field, message))

    def run(self) -> list[Problem]:
        self.cameras()
        self.trackers()
        self.encoders()
        self.events()
        return self.problems

    def overlap(self, file: Path, t: np.ndarray, side: str | None, what: str) -> None:
        if side not in self.camera_span or len(t) == 0:
            return
        name, c0, c1 = self.camera_span[side]
        t0, t1 = int(t.min()), int(t.max())
        if t1 < c0 or t0 > c1:
            self.add(
                file,
                f"{what} host_time_ns span [{t0}, {t1}] does not overlap camera {name!r} "
                f"[{c0}, {c1}]: wrong clock or unit?",
                field="host_time_ns",
            )

    def cameras(self) -> None:
        for _, cam in _items(self.doc, "cameras"):
            path = self.path(cam.get("timestamps_file"))
            if path is None:
                continue
            ts = raw_logs.read_timestamps_csv(path)
            self.problems += ts.problems
            if ts.n_data_rows == 0 and not ts.problems:
                self.add(path, "no frames")
            side = _str(cam, "side")
            if len(ts) and side is not None:
                t = ts.host_time_ns
                self.camera_span[side] = (str(cam.get("name")), int(t.min()), int(t.max()))

    def trackers(self) -> None:
        for _, tr in _items(self.doc, "trackers"):
            path = self.path(tr.get("pose_log"))
            if path is None:
                continue
            fmt = _str(tr, "pose_format")
            log = raw_logs.read_tracker_log(path, fmt if fmt in raw_logs.POSE_FORMATS else None)
            self.problems += log.problems
            role = _str(tr, "role")
            unusable = log.pose_format is None or (log.problems and len(log) == 0)
            if role == "spare" or unusable:
                continue
            if len(log) == 0:
                self.add(path, f"no pose rows for the {role} tracker")
            elif not log.trustworthy.any():
                self.add(
                    path,
                    f"no trustworthy pose (pose_valid=1, connected=1, tracking_result=200) "
                    f"in {len(log)} rows of the {role} tracker",
                )
            side = None if role is None else _GRIPPER_ROLE_SIDE.get(role)
            self.overlap(path, log.host_time_ns, side, "pose log")

    def encoders(self) -> None:
        for _, g in _items(self.doc, "grippers"):
            path = self.path(g.get("encoder_log"))
            if path is None:
                continue
            enc = raw_logs.read_encoder_csv(path)
            self.problems += enc.problems
            if len(enc) == 0:
                if not enc.problems:
                    self.add(path, "no encoder rows")
                continue
            rng = g.get("width_range_m")
            if isinstance(rng, list) and len(rng) == 2 and all(map(_is_num, rng)):
                lo, hi = rng[0] - ENCODER_RANGE_SLACK_M, rng[1] + ENCODER_RANGE_SLACK_M
                out = np.flatnonzero((enc.width_m < lo) | (enc.width_m > hi))
                if len(out):
                    i = out[0]
                    self.add(
                        path,
                        f"{len(out)} width(s) outside width_range_m {rng} by more than "
                        f"{ENCODER_RANGE_SLACK_M} m, first {enc.width_m[i]} (metres expected)",
                        line=int(enc.line[i]),
                        field="width_m",
                    )
            self.overlap(path, enc.host_time_ns, _str(g, "side"), "encoder log")

    def events(self) -> None:
        path = self.path(self.doc.get("events_file"))
        if path is None:
            return
        ev = raw_logs.read_events_csv(path)
        self.problems += ev.problems
        if ev.n_out_of_order:
            self.add(path, f"{ev.n_out_of_order} event(s) out of time order", field="host_time_ns")
        open_line: int | None = None
        for name, line in zip(ev.event.tolist(), ev.line.tolist(), strict=True):
            if name == "START":
                if open_line is not None:
                    self.add(
                        path,
                        f"START while the episode started at line {open_line} is still open",
                        line=line,
                        field="event",
                    )
                open_line = line
            else:
                if open_line is None:
                    self.add(path, f"{name} with no open episode", line=line, field="event")
                open_line = None
        if open_line is not None:
            self.add(
                path, "START is never followed by STOP or ABORT", line=open_line, field="event"
            )

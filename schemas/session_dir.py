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
from schemas.video_probe import probe_video

# Encoder widths beyond the mechanical range by more than this are a unit or scale error.
ENCODER_RANGE_SLACK_M = 0.01


def pose_log_unusable(log: raw_logs.TrackerLog, role: str | None) -> str:
    """Why a gripper or reference tracker's pose log cannot place it ("" when it can): no rows,
    or not one trustworthy row. ``umi validate`` reports it; ingest quarantines a gripper's."""
    if len(log) == 0:
        return f"no pose rows for the {role} tracker"
    if not log.trustworthy.any():
        return (
            f"no trustworthy pose (pose_valid=1, connected=1, tracking_result=200) "
            f"in {len(log)} rows of the {role} tracker"
        )
    return ""


def unlisted_pose_logs(doc: dict[str, Any], session_dir: Path) -> list[Path]:
    """``trackers/*.csv`` files that no tracker of session.json names (their data would be lost)."""
    folder = session_dir / "trackers"
    if not folder.is_dir():
        return []
    listed = {
        (session_dir / tr["pose_log"]).resolve()
        for _, tr in _items(doc, "trackers")
        if isinstance(tr.get("pose_log"), str)
    }
    return [p for p in sorted(folder.glob("*.csv")) if p.resolve() not in listed]


UNLISTED_POSE_LOG = "pose log of a tracker session.json does not list: ignored"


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
        for extra in unlisted_pose_logs(self.doc, self.dir):
            self.add(extra, UNLISTED_POSE_LOG)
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
            self.video(cam, ts)
            side = _str(cam, "side")
            if len(ts) and side is not None:
                t = ts.host_time_ns
                self.camera_span[side] = (str(cam.get("name")), int(t.min()), int(t.max()))

    def video(self, cam: dict[str, Any], ts: raw_logs.CameraTimestamps) -> None:
        """The MP4 opens, is whole, and has a frame for every timestamp row (and a row for every
        frame): what ingest would otherwise find out, quarantining or dropping frames."""
        path = self.path(cam.get("video_file"))
        if path is None:
            return
        probe = probe_video(path)
        if probe.problem:
            self.add(path, probe.problem)
        elif ts.n_data_rows and probe.n_frames != ts.n_data_rows:
            fewer = probe.n_frames < ts.n_data_rows
            self.add(
                path,
                f"{probe.n_frames} video frames but {ts.n_data_rows} timestamp rows in "
                f"{ts.file}: {abs(ts.n_data_rows - probe.n_frames)} "
                + ("rows have no frame" if fewer else "frames have no timestamp row"),
            )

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
            why = pose_log_unusable(log, role)
            if why:
                self.add(path, why)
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

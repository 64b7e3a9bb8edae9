"""Everything ingest reads from a raw session folder, read once, validated, and hashed.

Fatal problems (no readable session.json, a missing video, no usable camera, a gripper tracker
without one trustworthy pose) raise
:class:`IngestError`, which the runner turns into a quarantine record; row-level problems in the
CSV files are kept as notes (the rows are dropped and counted) so one bad line never costs a session.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

from schemas.errors import UserError
from schemas.problems import Problem, ValidationError
from schemas.raw_logs import (
    CameraTimestamps,
    EventLog,
    TrackerLog,
    read_events_csv,
    read_timestamps_csv,
    read_tracker_log,
)
from schemas.session import load_session
from schemas.session_dir import UNLISTED_POSE_LOG, pose_log_unusable, unlisted_pose_logs
from schemas.versioning import SchemaVersionError


class IngestError(UserError, RuntimeError):
    """A session that cannot be ingested; the message says which file and why."""

    def __init__(self, message: str, problems: list[Problem] | None = None):
        super().__init__(message)
        self.problems = list(problems or [])


class OutputError(UserError, RuntimeError):
    """The output folder cannot be written (full, read-only, not a folder): no session is at
    fault, so the run stops instead of quarantining sessions."""


@dataclass
class SessionInputs:
    root: Path
    doc: dict
    session_json: bytes
    cameras: dict[str, dict]  # side -> camera entry
    timestamps: dict[str, CameraTimestamps]  # side -> rows
    trackers: dict[str, dict]  # role -> tracker entry
    logs: dict[str, TrackerLog]  # role -> rows
    grippers: dict[str, dict]  # side -> gripper entry
    events: EventLog | None
    notes: list[Problem] = field(default_factory=list)

    @property
    def session_id(self) -> str:
        return self.doc["session_id"]

    @property
    def sides(self) -> list[str]:
        """Arms with a camera and a gripper tracker, right first."""
        return [s for s in ("right", "left") if s in self.cameras and f"{s}_gripper" in self.logs]


def read_inputs(root: Path) -> SessionInputs:
    root = Path(root)
    if not (root / "session.json").is_file():
        raise IngestError(f"{root}: no session.json: not a raw session folder")
    try:
        doc = load_session(root)
    except (ValidationError, SchemaVersionError) as exc:
        raise IngestError(str(exc), getattr(exc, "problems", None)) from exc
    notes: list[Problem] = []
    cameras = {c["side"]: c for c in doc["cameras"]}
    for cam in cameras.values():
        if not (root / cam["video_file"]).is_file():
            raise IngestError(f"{root / cam['video_file']}: video file missing")
    timestamps = {}
    for side, cam in cameras.items():
        ts = read_timestamps_csv(root / cam["timestamps_file"])
        notes += ts.problems
        if len(ts) == 0:
            raise IngestError(
                f"{root / cam['timestamps_file']}: no usable timestamp rows", ts.problems
            )
        timestamps[side] = ts
    trackers = {t["role"]: t for t in doc["trackers"] if t["role"] != "spare"}
    logs = {}
    for role, entry in trackers.items():
        log = read_tracker_log(root / entry["pose_log"], entry["pose_format"])
        notes += log.problems
        arm = role.removesuffix("_gripper") if role.endswith("_gripper") else ""
        why = pose_log_unusable(log, role) if arm in cameras else ""
        if why:  # its arm can have no valid frame: no episode could come of the session
            raise IngestError(f"{root / entry['pose_log']}: {why}", notes)
        logs[role] = log
    for extra in unlisted_pose_logs(doc, root):
        notes.append(Problem(str(extra), "", "", UNLISTED_POSE_LOG))
    events = None
    if doc.get("events_file"):
        events = read_events_csv(root / doc["events_file"])
        notes += events.problems
    grippers = {g["side"]: g for g in doc.get("grippers", [])}
    inputs = SessionInputs(
        root=root,
        doc=doc,
        session_json=(root / "session.json").read_bytes(),
        cameras=cameras,
        timestamps=timestamps,
        trackers=trackers,
        logs=logs,
        grippers=grippers,
        events=events,
        notes=notes,
    )
    if not inputs.sides:
        raise IngestError(f"{root}: no gripper side has both a camera and a tracker")
    return inputs


def input_hash(inputs: SessionInputs, options: str) -> str:
    """sha256 over every file the session references, in a fixed order, plus ingest's options."""
    h = hashlib.sha256(options.encode())
    files = ["session.json"]
    doc = inputs.doc
    for cam in doc["cameras"]:
        files += [cam["video_file"], cam["timestamps_file"]]
    files += [t["pose_log"] for t in doc["trackers"]]
    files += [g["encoder_log"] for g in doc.get("grippers", []) if g.get("encoder_log")]
    if doc.get("events_file"):
        files.append(doc["events_file"])
    for rel in files:
        h.update(rel.encode() + b"\0")
        with open(inputs.root / rel, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return "sha256:" + h.hexdigest()

"""File-level faults: what a broken recorder or a bad copy leaves on disk (see umi_sim.faults)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from umi_sim.files import write_json
from umi_sim.rig import Rig


def damage_files(root: Path, cfg, doc: dict, rig: Rig, truth: dict, rng) -> None:
    """File-level faults: what a broken recorder or a bad copy leaves on disk."""
    f = set(cfg.faults)

    def record(name: str, **info) -> None:
        truth["faults"].append({"name": name, **info})

    if "swapped_trackers" in f:
        a, b = doc["trackers"][0], doc["trackers"][1]
        a["role"], b["role"] = b["role"], a["role"]
        a["extrinsics"], b["extrinsics"] = b["extrinsics"], a["extrinsics"]
        write_json(root / "session.json", doc)
        record("swapped_trackers", serials=[a["serial"], b["serial"]])
    video = root / "right_camera.mp4"
    if "truncated_video" in f:
        data = video.read_bytes()
        video.write_bytes(data[: int(len(data) * 0.6)])
        record("truncated_video", file=video.name, kept_bytes=int(len(data) * 0.6))
    if "missing_video" in f:
        video.unlink()
        record("missing_video", file=video.name)
    ts = root / "right_camera_timestamps.csv"
    lines = ts.read_text().splitlines(keepends=True)
    if "missing_timestamp_lines" in f:
        keep = len(lines) - max(1, int(0.05 * (len(lines) - 1)))
        ts.write_text("".join(lines[:keep]))
        record("missing_timestamp_lines", file=ts.name, first_missing_line=keep + 1)
    if "extra_timestamp_lines" in f:
        counter, dev, host = (int(v) for v in lines[-1].strip().split(","))
        extra = [
            f"{counter + k},{dev + k * 33_333_333},{host + k * 33_333_333}\n" for k in range(1, 16)
        ]
        ts.write_text("".join(lines + extra))
        record("extra_timestamp_lines", file=ts.name, n_extra=15)
    if "non_monotonic_timestamps" in f:
        i = len(lines) // 2
        lines[i], lines[i + 1] = lines[i + 1], lines[i]
        lines[i + 40], lines[i + 41] = lines[i + 41], lines[i + 40]
        ts.write_text("".join(lines))
        record("non_monotonic_timestamps", file=ts.name, lines=[i + 1, i + 2, i + 41, i + 42])
    if "corrupt_tracker_rows" in f:
        path = root / "trackers" / f"{rig.tracker_serials['right_gripper']}.csv"
        rows = path.read_text().splitlines(keepends=True)
        picks = sorted(rng.choice(np.arange(20, len(rows) - 20), 12, replace=False).tolist())
        bad = []
        for k, i in enumerate(picks):
            fields = rows[i].rstrip("\n").split(",")
            if k % 4 == 0:
                fields[4] = "nan"
            elif k % 4 == 1:
                fields = fields[:7]
            elif k % 4 == 2:
                fields[0] = "12x9"
            else:
                fields[-1] = ""
            rows[i] = ",".join(fields) + "\n"
            bad.append(i + 1)
        path.write_text("".join(rows))
        record("corrupt_tracker_rows", file=f"trackers/{path.name}", lines=bad)
    if "unknown_tracker_serial" in f:
        src = root / "trackers" / f"{rig.tracker_serials['static_reference']}.csv"
        shutil.copyfile(src, root / "trackers" / "LHR-0BADCAFE.csv")
        record("unknown_tracker_serial", file="trackers/LHR-0BADCAFE.csv")
    if "corrupt_session_json" in f:
        text = (root / "session.json").read_text()
        (root / "session.json").write_text(text[: int(len(text) * 0.7)])
        record("corrupt_session_json", file="session.json")

"""Shared fixtures. ``valid_session_dir``: a small raw session (format v1) written by hand.

The session: two cameras (right, left), 2 s at 30 Hz; four trackers (right gripper in openvr_3x4,
left gripper in pos_quat wxyz, a static reference, a spare in pos_quat xyzw), 2 s at 200 Hz; the
right gripper measures width with finger tags, the left with an encoder; one START/STOP episode.
The videos are real but tiny (64x48, one frame per timestamp row, grey): ``umi validate`` opens
them and counts their packets; nothing here looks at their pixels.
"""

from __future__ import annotations

import copy
import functools
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from schemas.raw_logs import (
    write_encoder_csv,
    write_events_csv,
    write_timestamps_csv,
    write_tracker_log,
)
from schemas.session import calibration_hash

T0_NS = 1_700_000_000_000_000_000
SECOND_NS = 1_000_000_000


def _extrinsics(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    T_tcp = make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.0, 0.05, 0.15])
    T_cam = make_T(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-0.1, 0.1, 3))
    return {
        "T_tracker_tcp": T_tcp.tolist(),
        "T_tracker_camera": T_cam.tolist(),
        "calibration_hash": calibration_hash(T_tcp, T_cam),
        "residual_mm": 1.2,
        "residual_deg": 0.4,
    }


def _camera(side: str, serial: str) -> dict:
    return {
        "name": f"{side}_camera",
        "serial": serial,
        "side": side,
        "model": "Hikrobot MV-CS016-10UC",
        "fps_nominal": 30,
        "exposure_s": 0.02,
        "intrinsics": {
            "width": 1440,
            "height": 1080,
            "fx": 1100.0,
            "fy": 1100.0,
            "cx": 720.5,
            "cy": 540.25,
            "distortion_model": "plumb_bob",
            "distortion": [-0.1, 0.01, 0.0, 0.0, 0.0],
        },
        "video_file": f"{side}_camera.mp4",
        "timestamps_file": f"{side}_camera_timestamps.csv",
    }


def make_session_doc() -> dict:
    """The session.json of the fixture session."""
    return {
        "schema_version": "1.0",
        "session_id": "test-session_0001",
        "site": "home-0007",
        "collector_id": "op-42",
        "recorded_at_utc": "2025-03-01T14:03:00Z",
        "task": {
            "task_id": "A038",
            "brief": "A038 Wiping: clean diverse household surfaces with a damp cloth",
            "family": "surface_interaction",
            "objects": ["sponge", "red cup"],
        },
        "cameras": [_camera("right", "DA0000001"), _camera("left", "DA0000002")],
        "trackers": [
            {
                "serial": "LHR-1A2B3C4D",
                "role": "right_gripper",
                "pose_log": "trackers/LHR-1A2B3C4D.csv",
                "pose_format": "openvr_3x4",
                "extrinsics": _extrinsics(1),
            },
            {
                "serial": "LHR-5E6F7A8B",
                "role": "left_gripper",
                "pose_log": "trackers/LHR-5E6F7A8B.csv",
                "pose_format": "pos_quat",
                "extrinsics": _extrinsics(2),
            },
            {
                "serial": "LHR-0C0D0E0F",
                "role": "static_reference",
                "pose_log": "trackers/LHR-0C0D0E0F.csv",
                "pose_format": "openvr_3x4",
            },
            {
                "serial": "LHR-99AABBCC",
                "role": "spare",
                "pose_log": "trackers/LHR-99AABBCC.csv",
                "pose_format": "pos_quat",
            },
        ],
        "grippers": [
            {
                "side": "right",
                "width_source": "finger_tags",
                "tag_ids": [0, 1],
                "tag_size_m": 0.016,
                "width_calibration": {
                    "tag_distance_at_min_m": 0.02,
                    "tag_distance_at_max_m": 0.108,
                    "width_min_m": 0.0,
                    "width_max_m": 0.088,
                },
                "width_range_m": [0.0, 0.088],
            },
            {
                "side": "left",
                "width_source": "encoder",
                "encoder_log": "left_encoder.csv",
                "width_range_m": [0.0, 0.088],
            },
        ],
        "events_file": "events.csv",
        "clock_offsets": {
            "right_camera": {"offset_ns": 2_970_000, "drift_ppm": 1.5, "source": "calibrated"}
        },
    }


@functools.cache
def tiny_mp4(n_frames: int) -> bytes:
    """An H.264 MP4 of ``n_frames`` grey 64x48 frames (encoded once per size)."""
    from umi_sim.camera import H264Writer

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "v.mp4"
        with H264Writer(path, 64, 48) as writer:
            for _ in range(n_frames):
                writer.write(np.full((48, 64, 3), 128, np.uint8))
        return path.read_bytes()


def write_session_files(session_dir: Path, doc: dict) -> None:
    """Write session.json and every file ``doc`` names (valid contents) into ``session_dir``."""
    session_dir.mkdir(parents=True, exist_ok=True)
    (session_dir / "session.json").write_text(json.dumps(doc, indent=2), encoding="utf-8")
    n_frames = 60
    for k, cam in enumerate(doc["cameras"]):
        (session_dir / cam["video_file"]).write_bytes(tiny_mp4(n_frames))
        frame = np.arange(n_frames, dtype=np.int64)
        frame[30:] += 1  # one frame lost before reaching the host
        counter = frame + 1000 * k
        device = frame * 33_333_333 + 5_000_000_000 * (k + 1)
        host = T0_NS + frame * 33_333_333 + 3_000_000
        write_timestamps_csv(session_dir / cam["timestamps_file"], counter, device, host)
    n_poses = 400
    t = T0_NS + np.arange(n_poses, dtype=np.int64) * 5_000_000
    for k, tr in enumerate(doc["trackers"]):
        R = Rotation.random(n_poses, random_state=10 + k).as_matrix()
        T = make_T(R, np.random.default_rng(k).uniform(-1, 1, (n_poses, 3)))
        ok = np.ones(n_poses, dtype=bool)
        quat_order = "xyzw" if tr["role"] == "spare" else "wxyz"
        write_tracker_log(
            session_dir / tr["pose_log"],
            t,
            T,
            ok,
            ok,
            np.full(n_poses, 200),
            pose_format=tr["pose_format"],
            quat_order=quat_order,
        )
    for g in doc["grippers"]:
        if "encoder_log" in g:
            te = T0_NS + np.arange(200, dtype=np.int64) * 10_000_000
            width = 0.044 + 0.04 * np.sin(np.linspace(0, 6, 200))
            write_encoder_csv(session_dir / g["encoder_log"], te, width)
    if "events_file" in doc:
        times = [T0_NS + SECOND_NS // 5, T0_NS + 9 * SECOND_NS // 5]
        write_events_csv(session_dir / doc["events_file"], times, ["START", "STOP"])


@pytest.fixture
def valid_session_doc() -> dict:
    """A fresh copy of the fixture session's session.json, free to mutate."""
    return copy.deepcopy(make_session_doc())


@pytest.fixture
def valid_session_dir(tmp_path: Path) -> Path:
    """A valid raw session directory (see the module docstring)."""
    session_dir = tmp_path / "session"
    write_session_files(session_dir, make_session_doc())
    return session_dir


@pytest.fixture(scope="session")
def sim_episodes(tmp_path_factory) -> tuple[Path, Path]:
    """(session_dir, episodes_dir): a 1-minute bimanual simulated session (seed 13, task A038,
    three START..STOP episodes, 480x360), ingested once for the whole test run. Shared by the later
    stages' tests (annotate, shard, tokenizer, curate): treat both folders as read-only; copy what a
    test must change. Ground truth is in ``session_dir / "ground_truth"``.
    """
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    root = tmp_path_factory.mktemp("sim_episodes")
    session = simulate(
        root / "session", SimConfig(seed=13, minutes=1.0, task_id="A038")
    ).session_dir
    episodes = root / "episodes"
    ingest_many([session], episodes, IngestOptions())
    return session, episodes


# Fixtures whose work one test process does once for every module that uses them.
_SHARED_FIXTURES = frozenset({"sim_episodes", "labelled_episodes", "written_shards"})


def pytest_collection_modifyitems(config, items) -> None:
    """Groups for pytest-xdist's ``--dist loadgroup`` (``make test`` runs two processes): a
    module stays in one process (its module fixtures are built once), and so do all the modules
    that use a shared session fixture (built once per process, so each copy costs minutes). A
    module's own ``xdist_group`` mark wins."""
    by_module: dict[str, list] = {}
    for item in items:
        by_module.setdefault(item.nodeid.split("::")[0], []).append(item)
    for module, its in by_module.items():
        if any(item.get_closest_marker("xdist_group") for item in its):
            continue
        shared = any(_SHARED_FIXTURES & set(item.fixturenames) for item in its)
        group = "sim_episodes" if shared else module
        for item in its:
            item.add_marker(pytest.mark.xdist_group(group))

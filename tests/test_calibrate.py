"""``umi calibrate`` against the simulator: a simulated calibration recording in, the rig's true
extrinsics out, accepted on held-out residuals, written into a session that then validates; broken
recordings rejected with a reason.

The recording is simulated once per module and only read; tests that break it work on a copy.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.raw_logs import read_tracker_log, write_tracker_log
from schemas.session import calibration_hash, load_session, validate_session_dir
from umi_ingest.calibration.calibrate import (
    ACCEPT_DEG,
    ACCEPT_MM,
    NOMINAL_R_CAMERA_TCP,
    CalibrationRejected,
    calibrate_session,
    write_calibration,
)
from umi_sim.calibration import simulate_calibration
from umi_sim.session import SimConfig, simulate

SEED = 4


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("calibration") / "rec"
    return simulate_calibration(out, seed=SEED, n_poses=15, n_pivots=11)


@pytest.fixture(scope="module")
def result(recording):
    return calibrate_session(recording)


def truth(recording: Path) -> dict:
    return json.loads((recording / "ground_truth" / "truth.json").read_text())["calibration"]


def errors(T_est: np.ndarray, T_true) -> tuple[float, float]:
    """(mm, deg) between two poses."""
    T_true = np.asarray(T_true)
    d = np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000.0
    R = T_est[:3, :3].T @ T_true[:3, :3]
    return d, float(np.rad2deg(Rotation.from_matrix(R).magnitude()))


def tracker_log_path(recording: Path, role: str) -> Path:
    doc = json.loads((recording / "session.json").read_text())
    return recording / next(t["pose_log"] for t in doc["trackers"] if t["role"] == role)


def test_recording_is_a_valid_calibration_session(recording):
    assert validate_session_dir(recording) == []
    doc = load_session(recording)
    assert doc["purpose"] == "calibration"
    assert not any("extrinsics" in t for t in doc["trackers"])
    holds = truth(recording)["holds"]
    for side in ("right", "left"):
        kinds = [h["kind"] for h in holds if h["side"] == side]
        assert kinds.count("board") == 15 and kinds.count("pivot") == 11


def test_recovers_the_true_extrinsics(recording, result):
    assert result.accepted, result.reason
    true = truth(recording)["extrinsics"]
    for side in ("right", "left"):
        g = result.grippers[side]
        assert g.accepted and g.reason is None
        assert 0 < g.residual_mm <= ACCEPT_MM and 0 < g.residual_deg <= ACCEPT_DEG
        assert g.hand_eye.n_test >= 2 and g.pivot.n_test >= 2
        mm, deg = errors(g.T_tracker_camera, true[side]["T_tracker_camera"])
        assert mm < 2.0 and deg < 0.5, (side, mm, deg)
        mm, deg = errors(g.T_tracker_tcp, true[side]["T_tracker_tcp"])
        assert mm < 2.0, (side, mm)
        # The TCP's orientation is the design's (a pivot cannot see it): what can be asked is
        # the measured camera orientation turned by the nominal R_camera_tcp, and that the
        # simulated rig's mount tolerance (0.01 rad per axis) stays a few degrees.
        R_true_tracker_camera = np.asarray(true[side]["T_tracker_camera"])[:3, :3]
        T_expected = np.asarray(true[side]["T_tracker_tcp"]).copy()
        T_expected[:3, :3] = R_true_tracker_camera @ NOMINAL_R_CAMERA_TCP
        assert errors(g.T_tracker_tcp, T_expected)[1] < 0.5
        assert deg < 3.0


def test_written_into_a_session_which_then_validates(result, tmp_path):
    session = simulate(tmp_path / "session", SimConfig(seed=SEED, minutes=0.1)).session_dir
    before = load_session(session)
    path = write_calibration(session, result)
    assert path == session / "session.json"
    assert validate_session_dir(session) == []
    after = load_session(session)
    for tracker in after["trackers"]:
        side = tracker["role"].removesuffix("_gripper")
        if side not in result.grippers:
            assert "extrinsics" not in tracker
            continue
        g, ext = result.grippers[side], tracker["extrinsics"]
        assert ext["calibration_hash"] == g.calibration_hash
        assert ext["calibration_hash"] == calibration_hash(
            ext["T_tracker_tcp"], ext["T_tracker_camera"]
        )
        assert np.allclose(ext["T_tracker_camera"], g.T_tracker_camera, atol=0, rtol=0)
        assert ext["residual_mm"] == pytest.approx(g.residual_mm, abs=1e-3)
        assert ext["residual_deg"] == pytest.approx(g.residual_deg, abs=1e-3)
    # Everything but the extrinsics is as it was, and no temporary file is left behind.
    for doc in (before, after):
        for tracker in doc["trackers"]:
            tracker.pop("extrinsics", None)
    assert before == after
    assert sorted(p.name for p in session.iterdir() if p.name.startswith(".")) == []


def test_refuses_another_trackers_calibration(result, tmp_path):
    target = tmp_path / "s.json"
    doc = json.loads((result.session_dir / "session.json").read_text())
    doc["trackers"][0]["serial"] = "LHR-00000000"
    target.write_text(json.dumps(doc))
    with pytest.raises(CalibrationRejected, match="extrinsics belong to one tracker"):
        write_calibration(target, result)
    assert json.loads(target.read_text()) == doc


def test_too_few_still_windows_is_rejected_and_not_written(recording, tmp_path):
    broken = tmp_path / "rec"
    shutil.copytree(recording, broken)
    # The recorder stopped a fifth of the way in: a handful of board views, no pivots.
    log = tracker_log_path(broken, "right_gripper")
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[: len(lines) // 5]) + "\n")
    result = calibrate_session(broken, sides=["right"])
    g = result.grippers["right"]
    assert not result.accepted and not g.accepted
    assert "need at least 10" in g.reason and "pivot windows" in g.reason
    assert result.reason.startswith("right: the board was seen in")
    text = (broken / "session.json").read_text()
    with pytest.raises(CalibrationRejected, match="calibration rejected, not written: right:"):
        write_calibration(broken, result)
    assert (broken / "session.json").read_text() == text


def test_mount_that_slipped_mid_recording_is_rejected(recording, tmp_path):
    broken = tmp_path / "rec"
    shutil.copytree(recording, broken)
    # Halfway through the board views the tracker turns 3 degrees and shifts 2 mm on its mount:
    # no single T_tracker_camera explains both halves.
    boards = [h for h in truth(recording)["holds"] if h["side"] == "right" and h["kind"] == "board"]
    t_slip = boards[len(boards) // 2]["t_start_ns"]
    path = tracker_log_path(broken, "right_gripper")
    log = read_tracker_log(path)
    slip = np.eye(4)
    slip[:3, :3] = Rotation.from_rotvec(np.deg2rad(3.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    slip[:3, 3] = [0.002, 0.0, 0.0]
    T = log.T.copy()
    after = log.host_time_ns >= t_slip
    T[after] = T[after] @ np.linalg.inv(slip)
    write_tracker_log(path, log.host_time_ns, T, log.pose_valid, log.connected, log.tracking_result)
    g = calibrate_session(broken, sides=["right"]).grippers["right"]
    assert not g.accepted
    assert g.residual_deg > ACCEPT_DEG or g.residual_mm > ACCEPT_MM
    assert "hand-eye held-out residual" in g.reason


def test_bad_holdout_is_refused(recording):
    with pytest.raises(ValueError, match="holdout"):
        calibrate_session(recording, holdout=0.9)


def test_cli_on_recordings_it_cannot_use(recording, tmp_path):
    """``umi calibrate`` from a shell: a recording without enough still windows is rejected with
    its reasons (exit 1); one with no still window at all, likewise; never a traceback."""
    exe = shutil.which("umi") or str(Path(sys.executable).parent / "umi")
    env = {**os.environ, "COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"}
    broken = tmp_path / "rec"
    shutil.copytree(recording, broken)
    log = tracker_log_path(broken, "right_gripper")
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:50]) + "\n")  # a quarter of a second: no still window
    done = subprocess.run(
        [exe, "calibrate", str(broken)], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 1, done.stdout + done.stderr
    assert "right gripper" in done.stdout and "rejected" in done.stdout
    assert "still windows" in done.stdout and "Traceback" not in done.stderr

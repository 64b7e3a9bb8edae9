"""The simulator against its own ground truth: what a real rig records, with realistic flaws.

Each session is simulated once per module (tests share them read-only) and read back through the
project's real readers, PyAV, OpenCV and cv2.aruco.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.poses import invert_T
from schemas.raw_logs import TrackingResult, read_timestamps_csv, read_tracker_log
from schemas.session import load_session, validate_session_dir
from umi_sim.session import SimConfig, simulate
from umi_sim.trackers import DROPOUT, DUPLICATE, NORMAL, OUT_OF_ORDER, OUTLIER


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return simulate(
        tmp_path_factory.mktemp("sim") / "s", SimConfig(seed=11, minutes=0.6, task_id="B012")
    ).session_dir


def truth(session: Path) -> dict:
    return json.loads((session / "ground_truth" / "truth.json").read_text())


def gt_frames(session: Path, side: str) -> dict[str, np.ndarray]:
    with np.load(session / "ground_truth" / f"{side}_camera.npz") as z:
        return dict(z)


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    a = simulate(tmp_path / "a", SimConfig(seed=5, minutes=0.1)).session_dir
    b = simulate(tmp_path / "b", SimConfig(seed=5, minutes=0.1)).session_dir
    c = simulate(tmp_path / "c", SimConfig(seed=6, minutes=0.1)).session_dir
    da, db, dc = tree_digest(a), tree_digest(b), tree_digest(c)
    assert "right_camera.mp4" in da and len(da) >= 12
    assert da == db
    assert da["right_camera.mp4"] != dc["right_camera.mp4"]
    assert da["session.json"] != dc["session.json"]


def test_refuses_non_empty_output(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        simulate(tmp_path / "x", SimConfig(minutes=0.1))
    assert (tmp_path / "x" / "keep.txt").read_text() == "mine"


def test_session_is_valid_format_v1(session):
    assert validate_session_dir(session) == []
    doc = load_session(session)
    assert {c["side"] for c in doc["cameras"]} == {"right", "left"}
    roles = {t["role"] for t in doc["trackers"]}
    assert roles == {"right_gripper", "left_gripper", "static_reference"}
    # The pipeline must never be pointed at the ground truth.
    assert "ground_truth" not in json.dumps(doc)


@pytest.mark.parametrize("side", ["right", "left"])
def test_videos_decode_with_pyav_and_opencv_one_frame_per_timestamp_line(session, side):
    ts = read_timestamps_csv(session / f"{side}_camera_timestamps.csv")
    assert ts.problems == []
    with av.open(str(session / f"{side}_camera.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        n_av = sum(1 for _ in container.decode(stream))
    cap = cv2.VideoCapture(str(session / f"{side}_camera.mp4"))
    n_cv = 0
    while cap.read()[0]:
        n_cv += 1
    cap.release()
    assert n_av == n_cv == len(ts) == len(gt_frames(session, side)["frame_counter"])


def test_frame_timing_30hz_with_drops_drift_and_offset(session):
    for side in ("right", "left"):
        ts = read_timestamps_csv(session / f"{side}_camera_timestamps.csv")
        gt = gt_frames(session, side)
        clock = truth(session)["clock"][f"{side}_camera"]
        np.testing.assert_array_equal(ts.frame_counter, gt["frame_counter"])
        period = np.median(np.diff(ts.device_time_ns)) / 1e9
        assert period == pytest.approx(1 / 30, rel=2e-4)
        # The offset is real: host stamps trail the true exposure by tens of ms, plus jitter.
        lag_ms = (ts.host_time_ns - gt["t_exposure_host_ns"]) / 1e6
        assert 15 <= clock["offset_ms"] <= 65
        assert np.median(lag_ms) == pytest.approx(clock["offset_ms"], abs=1.5)
        assert 0.2 < np.std(lag_ms) < 3.0
        # The device clock drifts against the host clock by the stated ppm.
        slope = np.polyfit(
            gt["t_exposure_host_ns"] - gt["t_exposure_host_ns"][0],
            ts.device_time_ns - ts.device_time_ns[0],
            1,
        )[0]
        assert (slope - 1) * 1e6 == pytest.approx(clock["drift_ppm"], abs=1.0)
    n_lost = sum(
        read_timestamps_csv(session / f"{s}_camera_timestamps.csv").n_lost_frames
        for s in ("right", "left")
    )
    assert n_lost == sum(len(gt_frames(session, s)["dropped_counters"]) for s in ("right", "left"))
    assert n_lost >= 1


def _tracker(session: Path, role: str):
    doc = load_session(session)
    entry = next(t for t in doc["trackers"] if t["role"] == role)
    log = read_tracker_log(session / entry["pose_log"], entry["pose_format"])
    with np.load(session / "ground_truth" / "trackers" / f"{entry['serial']}.npz") as z:
        return log, dict(z)


@pytest.mark.parametrize("role", ["right_gripper", "left_gripper", "static_reference"])
def test_tracker_rates_noise_and_glitches(session, role):
    log, gt = _tracker(session, role)
    assert log.problems == []
    assert len(log) == len(gt["kind"])
    t = np.sort(log.host_time_ns)
    rate = 1e9 / np.median(np.diff(t))
    assert 100 <= rate <= 250
    dt_ms = np.diff(t) / 1e6
    assert np.percentile(dt_ms[dt_ms > 0], 5) < 5.0 and np.percentile(dt_ms, 95) > 8.0

    normal = gt["kind"] == NORMAL
    err = log.T[normal, :3, 3] - gt["T_universe_tracker_true"][normal, :3, 3]
    assert 0.1e-3 < np.std(err) < 1e-3  # sub-millimetre jitter
    R_err = Rotation.from_matrix(
        np.swapaxes(gt["T_universe_tracker_true"][normal, :3, :3], 1, 2) @ log.T[normal, :3, :3]
    )
    assert np.median(R_err.magnitude()) < np.deg2rad(0.2)

    kinds = set(np.unique(gt["kind"]).tolist())
    assert {OUTLIER, DROPOUT, DUPLICATE, OUT_OF_ORDER} <= kinds
    assert log.n_duplicate_ts > 0 and log.n_out_of_order > 0
    # Outliers still claim Running_OK: only their pose gives them away.
    out = gt["kind"] == OUTLIER
    assert np.all(log.tracking_result[out] == TrackingResult.Running_OK)
    jump = np.linalg.norm(log.T[out, :3, 3] - gt["T_universe_tracker_true"][out, :3, 3], axis=1)
    flip = Rotation.from_matrix(
        np.swapaxes(gt["T_universe_tracker_true"][out, :3, :3], 1, 2) @ log.T[out, :3, :3]
    ).magnitude()
    assert np.all((jump > 0.015) | (flip > np.pi / 3))
    # Dropouts are reported through OpenVR's tracking result.
    assert np.all(~log.trustworthy[gt["kind"] == DROPOUT])


def test_static_reference_defines_the_world(session):
    log, gt = _tracker(session, "static_reference")
    T_universe_world = np.asarray(truth(session)["T_universe_world"])
    np.testing.assert_allclose(gt["T_universe_tracker_true"][0], T_universe_world, atol=1e-9)


def test_gripper_tracker_and_camera_agree_through_the_extrinsics(session):
    """The truth is consistent: tracker pose @ T_tracker_camera = camera pose, in the world frame."""
    doc = load_session(session)
    log, gt = _tracker(session, "right_gripper")
    T_world_universe = invert_T(np.asarray(truth(session)["T_universe_world"]))
    frames = gt_frames(session, "right")
    entry = next(t for t in doc["trackers"] if t["role"] == "right_gripper")
    T_tracker_camera = np.asarray(entry["extrinsics"]["T_tracker_camera"])
    i = np.argsort(gt["true_time_ns"])
    t_trk, T_trk = gt["true_time_ns"][i], gt["T_universe_tracker_true"][i]
    k = np.searchsorted(t_trk, frames["t_exposure_host_ns"][100])
    T_cam = T_world_universe @ T_trk[k] @ T_tracker_camera
    dt_s = (t_trk[k] - frames["t_exposure_host_ns"][100]) / 1e9
    # Nearest tracker sample is at most ~5 ms away and hands move < 1.5 m/s.
    assert (
        np.linalg.norm(T_cam[:3, 3] - frames["T_world_camera"][100][:3, 3]) < 1.5 * abs(dt_s) + 1e-3
    )


def _detect(image_rgb: np.ndarray, detector) -> dict[int, np.ndarray]:
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY))
    return (
        {}
        if ids is None
        else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    )


def _tag_centre_camera(corners_px: np.ndarray, K: np.ndarray, size_m: float) -> np.ndarray:
    h = size_m / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
    ok, _, tvec = cv2.solvePnP(
        obj, corners_px.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    assert ok
    return tvec.ravel()


@pytest.mark.parametrize("side", ["right", "left"])
def test_finger_tags_found_and_width_recovered_within_1mm(session, side):
    doc = load_session(session)
    cam = next(c for c in doc["cameras"] if c["side"] == side)
    grip = next(g for g in doc["grippers"] if g["side"] == side)
    intr = cam["intrinsics"]
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    cal = grip["width_calibration"]
    scale = (cal["width_max_m"] - cal["width_min_m"]) / (
        cal["tag_distance_at_max_m"] - cal["tag_distance_at_min_m"]
    )
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # as UMI's detector does
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params
    )
    gt = gt_frames(session, side)
    a, b = grip["tag_ids"]
    found, errors = 0, []
    with av.open(str(session / cam["video_file"])) as container:
        for i, frame in enumerate(container.decode(video=0)):
            tags = _detect(frame.to_ndarray(format="rgb24"), detector)
            if a in tags and b in tags:
                found += 1
                d = np.linalg.norm(
                    _tag_centre_camera(tags[b], K, grip["tag_size_m"])
                    - _tag_centre_camera(tags[a], K, grip["tag_size_m"])
                )
                width = cal["width_min_m"] + scale * (d - cal["tag_distance_at_min_m"])
                errors.append(abs(width - gt["width_m"][i]))
    visible = int(gt["tags_visible"].sum())
    assert found >= 0.95 * visible
    errors_mm = np.asarray(errors) * 1e3
    assert np.percentile(errors_mm, 95) <= 1.0, f"p95 {np.percentile(errors_mm, 95):.2f} mm"
    assert np.median(errors_mm) <= 0.5
    # The widths really vary over the session, so this is not a constant being matched.
    assert np.ptp(gt["width_m"]) > 0.02


def test_labels_in_truth_cover_clips_and_steps(session):
    t = truth(session)
    assert t["clips"] and t["steps"]
    n = len(gt_frames(session, "right")["frame_counter"])
    for step in t["steps"]:
        a, b = step["frames"]["right_camera"]
        assert 0 <= a < b <= n
        assert step["hand"] in ("right", "left", "both")
        assert step["object"] in load_session(session)["task"]["objects"]
    events = [e["event"] for e in t["events"]]
    assert events[0] == "START" and events.count("START") == len(t["clips"])


def test_calibration_hash_of_every_rig_matches_its_written_matrices():
    """The hash covers the matrices as session.json holds them (seed 35 once failed: rounding
    to 12 places, then to the hash's 9, differs from rounding once)."""
    from schemas.session import calibration_hash
    from umi_sim.rig import make_rig
    from umi_sim.session import session_rngs, tracker_entries

    for seed in range(60):
        for entry in tracker_entries(make_rig(session_rngs(seed)["rig"])):
            if "extrinsics" in entry:
                x = json.loads(json.dumps(entry["extrinsics"]))
                assert x["calibration_hash"] == calibration_hash(
                    x["T_tracker_tcp"], x["T_tracker_camera"]
                ), (seed, entry["serial"])

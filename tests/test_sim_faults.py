"""Each ``--fault`` leaves exactly the damage it names, where the ground truth says it is."""

from __future__ import annotations

import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from schemas.problems import ValidationError
from schemas.raw_logs import read_timestamps_csv, read_tracker_log
from schemas.session import load_session, validate_session_dir
from umi_sim.faults import FAULTS, check_faults
from umi_sim.session import SimConfig, simulate

SCENE_FAULTS = (
    "stuck_gripper",
    "frozen_frames",
    "motion_blur",
    "overexposure",
    "underexposure",
    "tag_occlusion",
    "long_tracking_loss",
    "tracker_never_valid",
    "tracker_unplugged",
    "universe_shift",
)


def _sim(tmp_path_factory, faults: tuple[str, ...], minutes: float = 0.1) -> Path:
    out = tmp_path_factory.mktemp("fault") / "s"
    return simulate(out, SimConfig(seed=21, minutes=minutes, faults=faults)).session_dir


def _truth(session: Path) -> dict:
    return json.loads((session / "ground_truth" / "truth.json").read_text())


def _fault(session: Path, name: str) -> dict:
    return next(f for f in _truth(session)["faults"] if f["name"] == name)


def _tracker_file(session: Path, role: str) -> Path:
    serial = next(s for s, r in _truth(session)["roles"].items() if r == role)
    return session / "trackers" / f"{serial}.csv"


@pytest.fixture(scope="module")
def scene_faults(tmp_path_factory) -> Path:
    return _sim(tmp_path_factory, SCENE_FAULTS, minutes=0.4)


def _frames(session: Path, side: str = "right") -> list[np.ndarray]:
    with av.open(str(session / f"{side}_camera.mp4")) as c:
        return [f.to_ndarray(format="gray") for f in c.decode(video=0)]


def test_unknown_fault_is_refused():
    with pytest.raises(ValueError, match="unknown fault"):
        check_faults(["stuck_gripper", "melted_lens"])
    assert set(SCENE_FAULTS) < set(FAULTS)


def test_every_scene_fault_is_recorded_in_the_truth(scene_faults):
    assert {f["name"] for f in _truth(scene_faults)["faults"]} == set(SCENE_FAULTS)


def test_stuck_gripper_never_closes(scene_faults):
    with np.load(scene_faults / "ground_truth" / "right_camera.npz") as z:
        assert np.ptp(z["width_m"]) < 1e-9


def test_image_faults_show_in_the_decoded_video(scene_faults):
    gray = _frames(scene_faults)

    def span(name):
        a, b = _fault(scene_faults, name)["frames"]
        assert b - a >= 30
        return a, b

    a, b = span("frozen_frames")
    inside = [np.abs(gray[i + 1].astype(int) - gray[i]).mean() for i in range(a, b - 1)]
    outside = [np.abs(gray[i + 1].astype(int) - gray[i]).mean() for i in range(5, 25)]
    assert np.median(inside) < 0.2 * np.median(outside)  # keyframes re-quantise, nothing moves

    a, b = span("motion_blur")
    sharp = np.median([cv2.Laplacian(gray[i], cv2.CV_64F).var() for i in range(5, 25)])
    blurred = np.median([cv2.Laplacian(gray[i], cv2.CV_64F).var() for i in range(a, b)])
    assert blurred < 0.3 * sharp

    normal = np.median([gray[i].mean() for i in range(5, 25)])
    a, b = span("overexposure")
    assert np.median([gray[i].mean() for i in range(a, b)]) > 1.5 * normal
    a, b = span("underexposure")
    assert np.median([gray[i].mean() for i in range(a, b)]) < 0.5 * normal


def test_tag_occlusion_hides_one_tag(scene_faults):
    gray = _frames(scene_faults)
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    a, b = _fault(scene_faults, "tag_occlusion")["frames"]

    def ids(i):
        _, found, _ = detector.detectMarkers(gray[i])
        return set() if found is None else set(found.ravel().tolist())

    assert all(ids(i) == {0} for i in range(a, b, 5))
    assert all(ids(i) == {0, 1} for i in range(5, 25, 5))


def test_tracker_faults_show_in_the_pose_logs(scene_faults):
    host_epoch = _truth(scene_faults)["host_epoch_ns"]
    right = read_tracker_log(_tracker_file(scene_faults, "right_gripper"))
    t_s = (right.host_time_ns - host_epoch) / 1e9
    loss = _fault(scene_faults, "long_tracking_loss")
    during = (t_s > loss["t_start_s"] + 0.01) & (t_s < loss["t_end_s"] - 0.01)
    assert during.sum() > 300 and not right.trustworthy[during].any()

    unplug = _fault(scene_faults, "tracker_unplugged")["t_start_s"]
    assert not right.connected[t_s > unplug + 0.01].any()
    assert t_s.max() < unplug + 0.6  # the poller stops listing a device that is gone

    left = read_tracker_log(_tracker_file(scene_faults, "left_gripper"))
    assert len(left) > 1000 and not left.trustworthy.any()
    assert any("trustworthy" in p.message for p in validate_session_dir(scene_faults))

    ref = read_tracker_log(_tracker_file(scene_faults, "static_reference"))
    t_ref = (ref.host_time_ns - host_epoch) / 1e9
    shift = _fault(scene_faults, "universe_shift")["t_start_s"]
    before = np.median(ref.T[ref.trustworthy & (t_ref < shift - 0.5), :3, 3], axis=0)
    after = np.median(ref.T[ref.trustworthy & (t_ref > shift + 0.5), :3, 3], axis=0)
    assert np.linalg.norm(after - before) > 0.1


def test_truncated_video_and_corrupt_rows_and_swapped_roles(tmp_path_factory):
    s = _sim(
        tmp_path_factory,
        ("truncated_video", "corrupt_tracker_rows", "swapped_trackers", "unknown_tracker_serial"),
    )
    lines = len(read_timestamps_csv(s / "right_camera_timestamps.csv"))
    decoded = 0
    try:
        with av.open(str(s / "right_camera.mp4")) as c:
            for _ in c.decode(video=0):
                decoded += 1
    except av.error.FFmpegError:
        pass  # how far a decoder gets into a cut MP4 varies: fewer frames, or an error
    assert decoded < 0.8 * lines

    bad = _fault(s, "corrupt_tracker_rows")
    log = read_tracker_log(s / bad["file"])
    reported = {int(p.where.split()[-1]) for p in log.problems if p.where.startswith("line")}
    assert set(bad["lines"]) <= reported

    doc = load_session(s)
    truth_roles = _truth(s)["roles"]
    listed = {t["serial"]: t["role"] for t in doc["trackers"]}
    swapped = _fault(s, "swapped_trackers")["serials"]
    assert all(listed[x] != truth_roles[x] for x in swapped)

    unknown = _fault(s, "unknown_tracker_serial")["file"]
    assert (s / unknown).exists()
    assert unknown not in {t["pose_log"] for t in doc["trackers"]}


@pytest.mark.parametrize(
    ("fault", "check"),
    [
        ("missing_video", lambda s, n, ps: any("right_camera.mp4" in str(p) for p in ps)),
        ("missing_timestamp_lines", lambda s, n, ps: n < len(_frames(s))),
        ("extra_timestamp_lines", lambda s, n, ps: n == len(_frames(s)) + 15),
        (
            "non_monotonic_timestamps",
            lambda s, n, ps: sum("increas" in p.message for p in ps) >= 2,
        ),
    ],
)
def test_file_faults(tmp_path_factory, fault, check):
    s = _sim(tmp_path_factory, (fault,))
    ts = read_timestamps_csv(s / "right_camera_timestamps.csv")
    assert check(s, ts.n_data_rows, validate_session_dir(s))


def test_corrupt_session_json_names_file_and_line(tmp_path_factory):
    s = _sim(tmp_path_factory, ("corrupt_session_json",))
    with pytest.raises(ValidationError) as err:
        load_session(s)
    assert "session.json" in str(err.value) and "line" in str(err.value)

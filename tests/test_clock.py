"""Clock alignment (umi_ingest.clock): device-to-host fit, motion rates, offset estimate, overrides.

A short simulated session with known camera-to-tracker offsets (55 ms, and 25 ms in a copy)
carries the end-to-end checks; synthetic signals cover the estimator's corner cases quickly.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from schemas.raw_logs import (
    CameraTimestamps,
    read_timestamps_csv,
    read_tracker_log,
    write_timestamps_csv,
)
from umi_ingest import clock
from umi_sim.session import SimConfig, simulate

MS = 1_000_000


def _truth(session: Path) -> dict:
    return json.loads((session / "ground_truth" / "truth.json").read_text())


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[float, Path]:
    """offset_ms -> a session with that right-camera offset: 0.3 min of seed 2 (clips from the
    start), simulated at 55 ms; the 25 ms one is a copy with every camera arrival 30 ms earlier,
    which is what a 30 ms shorter latency is."""
    root = tmp_path_factory.mktemp("clock")
    late = root / "offset55"
    simulate(late, SimConfig(seed=2, minutes=0.3, offset_ms=55.0))
    early = root / "offset25"
    shutil.copytree(late, early)
    truth = _truth(early)
    for name in ("right_camera", "left_camera"):
        ts = read_timestamps_csv(early / f"{name}_timestamps.csv")
        host = ts.host_time_ns - 30 * MS
        write_timestamps_csv(
            early / f"{name}_timestamps.csv", ts.frame_counter, ts.device_time_ns, host
        )
        truth["clock"][name]["offset_ns"] -= 30 * MS
        truth["clock"][name]["offset_ms"] -= 30.0
    (early / "ground_truth" / "truth.json").write_text(json.dumps(truth))
    return {25.0: early, 55.0: late}


@pytest.fixture(scope="module")
def alignments(sessions) -> dict[float, clock.ClockAlignment]:
    return {off: clock.align_session(path, "right_camera") for off, path in sessions.items()}


# ------------------------------------------------------------------------------------------
# Device clock


def test_device_clock_matches_truth(sessions):
    for path in sessions.values():
        truth = _truth(path)["clock"]
        for name in ("right_camera", "left_camera"):
            ts = read_timestamps_csv(path / f"{name}_timestamps.csv")
            fit = clock.device_to_host(ts)
            # The lower envelope is the maximum-likelihood line for exponential jitter; over 18 s
            # of frames its drift is good to 0.6 ppm rms (0.2 ppm over 30 s, 0.01 over 2 min).
            assert fit.drift_ppm == pytest.approx(truth[name]["drift_ppm"], abs=2.0)
            # Jitter removed: arrival - offset is the true exposure, well under a millisecond.
            exposure = np.load(path / "ground_truth" / f"{name}.npz")["t_exposure_host_ns"]
            arrival = fit.t_arrival_host_ns(ts.device_time_ns)
            err = arrival - truth[name]["offset_ns"] - exposure
            assert np.abs(err).max() < 0.1 * MS
            assert fit.n_outliers == 0


def _timestamps(device: np.ndarray, host: np.ndarray) -> CameraTimestamps:
    n = len(device)
    idx = np.arange(n, dtype=np.int64)
    return CameraTimestamps(
        "synthetic.csv", idx, device, host, idx, idx + 2, np.zeros(n, dtype=bool), n
    )


def test_device_clock_is_the_lower_envelope_and_ignores_an_impossible_stamp():
    rng = np.random.default_rng(0)
    n = 900
    exposure = np.arange(n) * 33_333_333 + 10**15
    device = (5 * 10**12 + exposure * (1 + 12e-6)).astype(np.int64)
    host = exposure + 40 * MS + rng.exponential(0.8 * MS, n).astype(np.int64)
    host[450] -= 30 * MS  # a stamp no transfer allows: earlier than the exposure itself
    fit = clock.device_to_host(_timestamps(device, host))
    assert fit.drift_ppm == pytest.approx(12.0, abs=1.0)
    assert fit.n_outliers == 1
    late = host - fit.t_arrival_host_ns(device)
    assert np.median(late) == pytest.approx(np.log(2) * 0.8 * MS, rel=0.15)  # exponential median
    assert np.abs(fit.t_arrival_host_ns(device) - (exposure + 40 * MS)).max() < 0.1 * MS


# ------------------------------------------------------------------------------------------
# Rates


def _smooth_motion(t_s: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N, 3, 3) and positions (N, 3) of a hand-like motion: a few slow sinusoids."""
    rng = np.random.default_rng(seed)
    freq = rng.uniform(0.2, 1.2, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    rotvec = np.einsum(
        "kd,nkd->nd", np.full((3, 3), 0.15), np.sin(freq * t_s[:, None, None] + phase)
    )
    p = np.einsum("kd,nkd->nd", np.full((3, 3), 0.05), np.cos(freq * t_s[:, None, None] + phase))
    return Rotation.from_rotvec(rotvec).as_matrix(), p + [0.0, 1.0, 0.0]


def test_tracker_rate_survives_flips_duplicates_and_disorder():
    rng = np.random.default_rng(1)
    t_s = np.cumsum(rng.uniform(1 / 250, 1 / 100, 3000))
    R, p = _smooth_motion(t_s)
    T = make_T(R, p)
    truth = make_T(R, p)
    for start in (400, 1200, 2100):  # flip bursts that still claim Running_OK
        flip = Rotation.from_rotvec([0.0, np.pi * 0.9, 0.0]).as_matrix()
        T[start : start + 4, :3, :3] = flip @ T[start : start + 4, :3, :3]
        T[start + 40 : start + 42, :3, 3] += 0.05  # and a position jump
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    order = np.arange(len(t_ns))
    order[[700, 701]] = order[[701, 700]]  # out of order
    order = np.insert(order, 900, 900)  # a duplicated read
    trusted = np.ones(len(order), dtype=bool)
    trusted[1500:1540] = False  # a dropout
    T_tc = make_T(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [0.01, 0.02, 0.03])
    rate = clock.tracker_rotation_rate(t_ns[order], T[order], trusted, T_tc, smooth_ns=0)

    clean = clock.tracker_rotation_rate(t_ns, truth, np.ones(len(t_ns), bool), T_tc, smooth_ns=0)
    both = np.isfinite(rate.omega).all(axis=1)
    assert both.mean() > 0.9
    common = np.isin(rate.t_ns, clean.t_ns)
    err = np.linalg.norm(rate.omega[common] - clean.omega[np.isin(clean.t_ns, rate.t_ns)], axis=1)
    err = err[np.isfinite(err)]
    assert np.median(err) < 1e-6  # same samples, same rates away from the glitches
    # No spike survives: a flip would read as tens of rad/s.
    assert np.nanmax(np.linalg.norm(rate.omega, axis=1)) < 2.0
    # The dropout is a gap (NaN), not an interpolated rate.
    gap_t = (t_ns[1505] + t_ns[1535]) // 2
    k = np.searchsorted(rate.t_ns, gap_t)
    assert not np.isfinite(rate.omega[k]).all()


def test_camera_rate_takes_decoded_frames_or_the_video(sessions):
    path = sessions[25.0]
    doc = json.loads((path / "session.json").read_text())
    cam = doc["cameras"][0]
    n = 90
    t = clock.device_to_host(read_timestamps_csv(path / cam["timestamps_file"]))
    t_ns = t.t_arrival_host_ns(read_timestamps_csv(path / cam["timestamps_file"]).device_time_ns)
    select = np.arange(len(t_ns)) < n
    from_video = clock.camera_rotation_rate(
        path / cam["video_file"], cam["intrinsics"], t_ns, select=select
    )
    full = [
        f
        for _, f in zip(
            range(n), clock.decode_gray(path / cam["video_file"], width=0), strict=False
        )
    ]
    from_frames = clock.camera_rotation_rate(full, cam["intrinsics"], t_ns[:n])
    assert len(from_video) == len(from_frames) > n - 5
    t_mid, omega = from_frames  # unpacks as (t_mid_ns, omega)
    np.testing.assert_array_equal(t_mid, from_video.t_ns)
    # Decoder scaling and OpenCV's differ by a little: the rates barely do.
    assert np.median(np.linalg.norm(omega - from_video.omega, axis=1)) < 0.02


# ------------------------------------------------------------------------------------------
# Offset


def _synthetic_rates(
    offset_ms: float, noise: float, seed: int = 0, seconds: float = 30.0, drift_ppm: float = 0.0
):
    """A tracker rate on a 1 ms grid and camera samples of it at 30 Hz, ``offset_ms`` later
    (plus ``drift_ppm`` of the time since the middle).

    Returns (camera mid times, camera rates, camera intervals, tracker times, tracker rates).
    """
    rng = np.random.default_rng(seed)
    t_trk = np.arange(0, int(seconds * 1e9), MS, dtype=np.int64) + 10**15
    s = (t_trk - t_trk[0]) * 1e-9
    omega = np.zeros((len(s), 3))
    for k in range(3):
        for f in rng.uniform(0.3, 2.0, 4):
            omega[:, k] += 0.3 * np.sin(2 * np.pi * f * s + rng.uniform(0, 2 * np.pi))
    # Sample k covers [t_trk[k], t_trk[k] + 1 ms): its integral runs over the nodes below.
    nodes = np.r_[t_trk, t_trk[-1] + MS].astype(np.float64)
    integral = np.vstack([np.zeros((1, 3)), np.cumsum(omega, axis=0) * 1e-3])
    frames = t_trk[0] + 300 * MS + np.arange(int((seconds - 0.6) * 30)) * 33_333_333
    a, b = frames[:-1], frames[1:]
    shift = offset_ms * MS + drift_ppm * 1e-6 * (frames[:-1] - frames[len(frames) // 2])
    cam = np.stack(
        [
            np.interp(b - shift, nodes, integral[:, k])
            - np.interp(a - shift, nodes, integral[:, k])
            for k in range(3)
        ],
        axis=1,
    ) / ((b - a)[:, None] * 1e-9)
    cam += rng.normal(0, noise, cam.shape)
    return (a + b) // 2, cam, b - a, t_trk + MS // 2, omega


def test_offset_of_synthetic_rates_is_sub_millisecond():
    t, cam, dt, t_trk, omega = _synthetic_rates(17.3, noise=0.05)
    est = clock.estimate_offset(t, cam, t_trk, omega, cam_dt_ns=dt)
    assert est.method == "xcorr_rotation"
    assert abs(est.offset_ms - 17.3) < 0.5
    assert est.confidence > 0.7
    assert est.second_peak_ratio < 0.5


def test_offset_drift_over_windows():
    t, cam, dt, t_trk, omega = _synthetic_rates(30.0, 0.05, seconds=150.0, drift_ppm=40.0)
    rates = clock.RotationRate(t, cam, dt)
    trk = clock.RotationRate(t_trk, omega, np.full(len(t_trk), MS))
    est = clock.estimate_offset(t, cam, t_trk, omega, cam_dt_ns=dt)
    assert abs(est.offset_ms - 30.0) < 0.5
    drift = clock.estimate_drift(rates, trk, est, window_s=25.0)
    assert len(drift.window_t_ns) == 6
    assert drift.significant
    assert drift.drift_ppm == pytest.approx(40.0, abs=5.0)
    # None where there is none.
    t, cam, dt, t_trk, omega = _synthetic_rates(30.0, 0.05, seconds=150.0)
    flat = clock.estimate_drift(clock.RotationRate(t, cam, dt), trk, est, window_s=25.0)
    assert not flat.significant and abs(flat.drift_ppm) < 5.0


def test_no_motion_gives_no_confidence():
    t, cam, dt, t_trk, omega = _synthetic_rates(17.3, noise=0.0)
    est = clock.estimate_offset(t, np.zeros_like(cam), t_trk, np.zeros_like(omega), cam_dt_ns=dt)
    assert est.confidence == 0.0
    assert est.method == "insufficient_motion"
    # Noise alone, without motion behind it, must not look like an answer either.
    rng = np.random.default_rng(3)
    est = clock.estimate_offset(
        t, rng.normal(0, 0.05, cam.shape), t_trk, rng.normal(0, 0.05, omega.shape), cam_dt_ns=dt
    )
    assert est.confidence < 0.2


@pytest.mark.parametrize("offset_ms", [25.0, 55.0])
def test_estimated_offset_within_2_ms(sessions, alignments, offset_ms):
    al = alignments[offset_ms]
    truth = _truth(sessions[offset_ms])["clock"]["right_camera"]
    assert al.source == clock.SOURCE_ESTIMATED
    assert al.estimate.method == "xcorr_rotation_translation"
    assert abs(al.offset_ms - truth["offset_ms"]) <= 2.0
    assert al.confidence > 0.6
    assert al.estimate.translation_gain == pytest.approx(1.0, abs=0.1)
    # Per-frame exposure times land on the true ones.
    exposure = np.load(sessions[offset_ms] / "ground_truth" / "right_camera.npz")[
        "t_exposure_host_ns"
    ]
    err = al.t_exposure_host_ns - exposure[al.frame_index]
    assert np.abs(np.median(err)) <= 2 * MS
    summary = json.loads(json.dumps(al.to_dict()))
    assert summary["source"] == "estimated" and summary["offset_ns"] == al.offset_ns


def test_idle_span_gives_low_confidence(sessions):
    """The first second of a session, before any clip: nothing moves but a ~1 mm sway."""
    path = sessions[25.0]
    doc = json.loads((path / "session.json").read_text())
    cam = doc["cameras"][0]
    ts = read_timestamps_csv(path / cam["timestamps_file"])
    t_ns = clock.device_to_host(ts).t_arrival_host_ns(ts.device_time_ns)
    events = (path / "events.csv").read_text().splitlines()[1:]
    first_start = min(int(line.split(",")[0]) for line in events if line.endswith("START"))
    idle = t_ns < first_start
    assert idle.sum() >= 25
    image = clock.camera_rotation_rate(
        path / cam["video_file"], cam["intrinsics"], t_ns, select=idle
    )
    log_doc = next(t for t in doc["trackers"] if t["role"] == "right_gripper")
    log = read_tracker_log(path / log_doc["pose_log"], log_doc["pose_format"])
    poses = clock.tracker_camera_poses(
        log.host_time_ns,
        log.T,
        log.trustworthy,
        np.array(log_doc["extrinsics"]["T_tracker_camera"]),
    )
    trk = poses.rotation_rate()
    est = clock.estimate_offset(
        image.t_ns,
        image.omega,
        trk.t_ns,
        trk.omega,
        cam_dt_ns=image.dt_ns,
        cam_translation=image.translation,
        cam_normal=image.normal,
        trk_poses=poses,
        min_samples=10,
    )
    assert est.confidence < 0.2


# ------------------------------------------------------------------------------------------
# Overrides


def _copy_with_offsets(src: Path, dst: Path, offsets: dict | None) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("ground_truth"))
    if offsets is not None:
        doc = json.loads((dst / "session.json").read_text())
        doc["clock_offsets"] = offsets
        (dst / "session.json").write_text(json.dumps(doc, indent=2))
    return dst


def test_calibrated_offset_in_session_json_wins(sessions, tmp_path):
    entry = {"right_camera": {"offset_ns": 31_400_000, "source": "calibrated"}}
    copy = _copy_with_offsets(sessions[25.0], tmp_path / "s", entry)
    al = clock.align_session(copy, "right_camera")
    assert al.source == clock.SOURCE_SESSION_JSON
    assert al.offset_ns == 31_400_000
    assert al.estimate is None  # nothing decoded
    assert al.calibrated == entry["right_camera"]
    np.testing.assert_array_equal(al.t_exposure_host_ns, al.t_arrival_host_ns - 31_400_000)
    # The other camera has no entry: it is estimated (from no frames here, to stay quick).
    left = clock.align_session(copy, "left_camera", frames=[])
    assert left.source == clock.SOURCE_ESTIMATED
    assert left.estimate.method == "no_samples" and left.confidence == 0.0


def test_argument_beats_session_json(sessions, tmp_path):
    entry = {"right_camera": {"offset_ns": 31_400_000, "source": "calibrated"}}
    copy = _copy_with_offsets(sessions[25.0], tmp_path / "s", entry)
    al = clock.align_session(copy, "right_camera", override_offset_ms=12.5)
    assert al.source == clock.SOURCE_ARGUMENT
    assert al.offset_ns == 12_500_000
    assert al.confidence == 1.0
    np.testing.assert_array_equal(al.t_exposure_host_ns, al.t_arrival_host_ns - 12_500_000)


def test_unknown_camera_is_an_error(sessions):
    with pytest.raises(KeyError):
        clock.align_session(sessions[25.0], "middle_camera")

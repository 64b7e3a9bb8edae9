"""Pose fusion: filter maths against filterpy and scipy, glitch rejection and gap rules on synthetic
tracks, accuracy against the simulator's ground truth, and glitch rejection on real VIVE data.

Simulated sessions are made once per module; thresholds are physical (mm, deg, ms) with margins,
never fitted to the simulator's noise model.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter, rts_smoother
from scipy.spatial.transform import Rotation

from schemas.poses import invert_T, make_T
from schemas.raw_logs import TrackerLog, TrackingResult, read_tracker_log
from umi_ingest.fusion.baselines import interpolate_poses, kf_forward
from umi_ingest.fusion.chain import initial_cov, predict_cov, update_cov
from umi_ingest.fusion.clean import SAME_STAMP_NS
from umi_ingest.fusion.fuse import (
    FusionConfig,
    Reject,
    apply_extrinsics,
    clean_samples,
    fuse_tracker,
    gripper_poses,
    world_from_reference,
)
from umi_ingest.fusion.gate import gate_samples
from umi_ingest.fusion.orientation import qexp, qlog, qmul
from umi_ingest.fusion.smooth import smooth_track, suffix_affine_scan
from umi_ingest.libsurvive import read_libsurvive
from umi_sim.session import SimConfig, simulate
from umi_sim.trackers import NORMAL, OUTLIER

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "vive_libsurvive"
NAN_CRASH = FIXTURES / "nan_crash_windows.rec.gz"
SECOND = 1_000_000_000


def needs_fixture(path: Path) -> None:
    if not path.exists():
        pytest.skip(
            f"real VIVE fixture {path.name} not found at {path.parent} (../shared/fixtures)"
        )


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return np.degrees((Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude())


# --------------------------------------------------------------------------------------------
# Synthetic tracks: smooth hand-like motion, irregular polling, VIVE-like noise


def synthetic(seconds=6.0, seed=0, noise_m=3e-4, noise_rad=math.radians(0.05), rate=(100, 250)):
    """``(t_ns, T_noisy, T_true)`` polled at irregular intervals between the two rates (Hz)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1 / rate[1], 1 / rate[0], int(seconds * rate[1])))
    t = t[t < seconds]
    pos = np.stack([0.2 * np.sin(1.3 * t), 0.15 * np.cos(0.9 * t), 0.1 * np.sin(2.1 * t)], 1)
    rv = np.stack([0.6 * np.sin(0.7 * t), 0.4 * np.cos(1.1 * t), 0.3 * t], 1)
    R = Rotation.from_rotvec(rv)
    T_true = make_T(R.as_matrix(), pos + [0.5, 1.0, -0.3])
    noise = Rotation.from_rotvec(rng.normal(0, noise_rad, (len(t), 3)))
    T = make_T((noise * R).as_matrix(), T_true[:, :3, 3] + rng.normal(0, noise_m, (len(t), 3)))
    return np.round(t * 1e9).astype(np.int64) + 10 * SECOND, T, T_true


def tracker_log(t_ns, T, trusted=None) -> TrackerLog:
    n = len(t_ns)
    ok = np.ones(n, dtype=bool) if trusted is None else np.asarray(trusted)
    d = np.diff(t_ns)
    return TrackerLog(
        file="synthetic",
        pose_format="openvr_3x4",
        quat_order=None,
        host_time_ns=np.asarray(t_ns, dtype=np.int64),
        T=T,
        pose_valid=ok.copy(),
        connected=np.ones(n, dtype=bool),
        tracking_result=np.where(ok, 200, 201).astype(np.int16),
        line=np.arange(2, n + 2),
        n_duplicate_ts=int((d == 0).sum()),
        n_out_of_order=int((d < 0).sum()),
    )


def frames(t_ns) -> np.ndarray:
    return np.arange(t_ns[0] + 50_000_000, t_ns[-1] - 50_000_000, 33_333_333)


# --------------------------------------------------------------------------------------------
# Maths


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(1)
    vs = np.concatenate(
        [rng.normal(0, 1, (50, 3)), rng.normal(0, 1e-9, (5, 3)), [[math.pi - 1e-7, 0, 0]]]
    )
    for v in vs:
        q = qexp(*v)
        np.testing.assert_allclose(q, Rotation.from_rotvec(v).as_quat(), atol=1e-12)
        np.testing.assert_allclose(
            qlog(q), Rotation.from_quat(q).as_rotvec(), atol=1e-9 if np.linalg.norm(v) < 3 else 1e-6
        )
    a, b = Rotation.random(2, random_state=3).as_quat()
    np.testing.assert_allclose(
        qmul(tuple(a), tuple(b)),
        (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat(),
        atol=1e-12,
    )


def test_suffix_scan_matches_the_backward_loop():
    rng = np.random.default_rng(2)
    n = 37
    C, b, A = (rng.normal(0, 0.5, (n - 1, 3, 3)) for _ in range(3))
    x_last, P_last = rng.normal(0, 1, (3, 3)), rng.normal(0, 1, (3, 3))
    x, P = suffix_affine_scan(C, b, A, x_last, P_last)
    xl, Pl = [x_last], [P_last]
    for k in range(n - 2, -1, -1):
        xl.insert(0, b[k] + C[k] @ xl[0])
        Pl.insert(0, A[k] + C[k] @ Pl[0] @ C[k].T)
    np.testing.assert_allclose(x, np.array(xl), atol=1e-10)
    np.testing.assert_allclose(P, np.array(Pl), atol=1e-10)


def test_chain_covariance_matches_filterpy():
    q, r = 4000.0, 2.5e-7
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[r]])
    P = initial_cov(r, 1.5, 20.0)
    kf.P = np.diag([r, 1.5**2, 20.0**2])
    for h in np.random.default_rng(3).uniform(0.001, 0.02, 40):
        kf.predict(
            F=np.array([[1, h, h * h / 2], [0, 1, h], [0, 0, 1]]),
            Q=Q_continuous_white_noise(3, h, q),
        )
        P = predict_cov(P, h, q)
        kf.update(np.array([0.0]))
        P, *_ = update_cov(P, r)
        np.testing.assert_allclose(np.array(P), kf.P[np.triu_indices(3)], rtol=1e-9, atol=1e-18)


def test_position_smoother_matches_filterpy_rts_with_queries_as_predict_steps():
    """Our forward filter + vectorised RTS = filterpy's filter + rts_smoother, per axis, with each
    query run as a predict-only step of the same pass."""
    t_ns, T, _ = synthetic(seconds=1.0, seed=4)
    cfg = FusionConfig()
    t = (t_ns - t_ns[0]) * 1e-9
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    g = gate_samples(t, T[:, :3, 3], quat, np.ones(len(t), bool), 0.1, cfg)
    assert len(g.tracks) == 1 and len(g.tracks[0]) == len(t)
    s = smooth_track(g.tracks[0], cfg.q_pos, cfg.q_rot)
    tq = np.sort(np.random.default_rng(5).uniform(t[0], t[-1], 30))
    p_query = s.at(tq)[0]

    events = np.concatenate([t, tq])
    is_query = np.r_[np.zeros(len(t), bool), np.ones(len(tq), bool)]
    order = np.argsort(events, kind="stable")
    for axis in range(3):
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.H, kf.R = np.array([[1.0, 0.0, 0.0]]), np.array([[cfg.r_pos]])
        kf.x = np.array([T[0, axis, 3], 0.0, 0.0])
        kf.P = np.diag([cfg.r_pos, cfg.init_speed_mps**2, cfg.init_accel_mps2**2])
        xs, Ps, Fs, Qs = [kf.x.copy()], [kf.P.copy()], [], []
        prev = t[0]
        for e in order[1:]:
            h = events[e] - prev
            prev = events[e]
            F = np.array([[1, h, h * h / 2], [0, 1, h], [0, 0, 1]])
            Q = Q_continuous_white_noise(3, h, cfg.q_pos)
            kf.predict(F=F, Q=Q)
            if not is_query[e]:
                kf.update(np.array([T[e, axis, 3]]))
            xs.append(kf.x.copy())
            Ps.append(kf.P.copy())
            Fs.append(F)
            Qs.append(Q)
        smoothed, *_ = rts_smoother(np.array(xs), np.array(Ps), [*Fs, np.eye(3)], [*Qs, np.eye(3)])
        ours_at_samples = s.position[:, axis]
        ref = smoothed[np.argsort(order)]  # back to [samples..., queries...]
        np.testing.assert_allclose(ours_at_samples, ref[: len(t), 0], atol=1e-9)
        np.testing.assert_allclose(p_query[:, axis], ref[len(t) :, 0], atol=1e-9)


# --------------------------------------------------------------------------------------------
# Synthetic tracks: what is rejected, what is bridged


def test_bursts_of_jumps_and_flips_are_rejected_and_the_motion_kept():
    t_ns, T, T_true = synthetic(seconds=8.0, seed=6)
    T = T.copy()
    injected = np.zeros(len(T), dtype=bool)
    rng = np.random.default_rng(7)
    for k, start in enumerate(range(100, len(T) - 100, 90)):
        burst = slice(start, start + 1 + k % 8)  # 1..8 samples, up to ~60 ms
        injected[burst] = True
        direction = rng.normal(0, 1, 3)
        direction /= np.linalg.norm(direction)
        if k % 2:
            T[burst, :3, 3] += direction * rng.uniform(0.02, 0.1)
        else:
            flip = Rotation.from_rotvec(direction * rng.uniform(0.5, 1.0) * np.pi)
            T[burst, :3, :3] = flip.as_matrix() @ T[burst, :3, :3]
    q = frames(t_ns)
    f = fuse_tracker(t_ns, T, np.ones(len(T), bool), q)
    assert f.rejected[injected].all()
    assert f.rejected[~injected].mean() < 0.005
    assert f.valid.all() and f.report.n_switches == 0
    truth_T = interpolate_poses(t_ns, T_true, np.ones(len(T), bool), q)[0]
    err_mm = np.linalg.norm(f.T[:, :3, 3] - truth_T[:, :3, 3], axis=1) * 1e3
    err_deg = angle_deg(f.T[:, :3, :3], truth_T[:, :3, :3])
    assert err_mm.max() < 1.0 and np.median(err_mm) < 0.3
    assert err_deg.max() < 0.5 and np.median(err_deg) < 0.05  # the worst: inside 60 ms bursts


def test_gaps_are_bridged_up_to_the_bound_and_never_beyond():
    t_ns, T, _ = synthetic(seconds=4.0, seed=8)
    ts = (t_ns - t_ns[0]) * 1e-9
    trusted = ~(((ts > 1.0) & (ts < 1.06)) | ((ts > 2.0) & (ts < 2.3)))
    q = frames(t_ns)
    tq = (q - t_ns[0]) * 1e-9
    f = fuse_tracker(t_ns, T, trusted, q)
    short = (tq > 1.0) & (tq < 1.06)
    long = (tq > 2.0) & (tq < 2.3)
    assert short.sum() >= 1 and long.sum() >= 8
    assert f.valid[short].all() and (f.gap_ms[short] > 50).all() and (f.gap_ms[short] < 100).all()
    assert not f.valid[long].any() and (f.gap_ms[long] > 300).all()
    assert np.isnan(f.T[long]).all() and np.isnan(f.pos_cov[long]).all()
    elsewhere = ~(short | long)
    assert f.valid[elsewhere].all() and (f.gap_ms[elsewhere] < 11).all()
    # The covariance grows inside a bridged gap.
    assert f.pos_cov[short, 0, 0].max() > 5 * np.median(f.pos_cov[elsewhere, 0, 0])
    assert (f.reason[~trusted] == Reject.UNTRUSTED).all()


def test_a_jump_that_stays_starts_a_new_track_and_is_not_interpolated_through():
    t_ns, T, T_true = synthetic(seconds=4.0, seed=9)
    ts = (t_ns - t_ns[0]) * 1e-9
    T, T_true = T.copy(), T_true.copy()
    for a in (T, T_true):
        a[ts >= 2.0, :3, 3] += [0.1, 0.0, 0.0]  # a re-acquisition 10 cm off, and it stays
    q = frames(t_ns)
    f = fuse_tracker(t_ns, T, np.ones(len(T), bool), q)
    assert f.report.n_switches == 1 and f.report.n_tracks == 2
    tq = (q - t_ns[0]) * 1e-9
    assert f.valid[np.abs(tq - 2.0) > 0.06].all()
    # Every valid frame is on one side of the step or the other: it is never smoothed over.
    truth = interpolate_poses(t_ns, T_true, np.ones(len(T), bool), q)[0]
    err = np.linalg.norm(f.T[f.valid, :3, 3] - truth[f.valid, :3, 3], axis=1)
    assert err.max() < 2e-3
    assert f.rejected.mean() < 0.01


def test_a_brief_wrong_solution_is_dropped_whole():
    """A solver that jumps to a wrong, self-consistent solution for 0.2 s and comes back."""
    t_ns, T, _ = synthetic(seconds=4.0, seed=10)
    ts = (t_ns - t_ns[0]) * 1e-9
    T = T.copy()
    wrong = (ts >= 2.0) & (ts < 2.2)
    T[wrong, :3, 3] += [0.0, 0.3, 0.0]
    f = fuse_tracker(t_ns, T, np.ones(len(T), bool), frames(t_ns))
    assert (f.reason[wrong] & Reject.SHORT_TRACK).all()
    assert f.report.n_dropped_tracks == 1
    assert f.rejected[~wrong].mean() < 0.01


def test_duplicated_and_out_of_order_rows_are_settled():
    t_ns, T, _ = synthetic(seconds=3.0, seed=11)
    n = len(t_ns)
    rows = np.arange(n)
    rows[[100, 101]] = rows[[101, 100]]  # logged out of order
    rows = np.insert(rows, [200, 300], [200, 300])  # identical repeats
    t_log, T_log = t_ns[rows].copy(), T[rows].copy()
    # Two readings on one stamp, 1 cm apart, both trusted: both kept, 1 ns apart in arrival order.
    conflicting = T_log[400].copy()
    conflicting[:3, 3] += 0.01
    t_log = np.insert(t_log, 400, t_log[400])
    T_log = np.insert(T_log, 400, conflicting, axis=0)
    log = tracker_log(t_log, T_log)
    t, T_clean, trusted, report = clean_samples(log)
    assert (np.diff(t) > 0).all()
    assert report.n_out_of_order == 1
    assert report.n_duplicate_identical == 2
    assert report.n_duplicate_conflicting == 0 and report.n_duplicate_kept == 1
    assert len(t) == n + 1 and trusted.all()
    np.testing.assert_array_equal(np.delete(t, 399), t_ns)
    assert t[399] == t[398] + SAME_STAMP_NS
    np.testing.assert_allclose(T_clean[398], conflicting)  # arrival order: the inserted row first
    with pytest.raises(ValueError, match="clean_samples"):
        fuse_tracker(t_log, T_log, np.ones(len(t_log), bool), frames(t_ns))
    q = frames(t_ns)
    a = fuse_tracker(t, T_clean, trusted, q)
    b = fuse_tracker(t_ns, T, np.ones(n, bool), q)
    assert a.accepted.all() and a.report.n_same_stamp_kept == 2
    # The same track: the pair weighs as one reading whose noise is the pair's spread.
    assert np.abs(a.T[:, :3, 3] - b.T[:, :3, 3]).max() < 2e-3
    assert angle_deg(a.T[:, :3, :3], b.T[:, :3, :3]).max() < 0.25
    # Ten centimetres apart is no noise: the group contradicts itself and both are rejected.
    T_far = T_clean.copy()
    T_far[398, :3, 3] += 0.1
    c = fuse_tracker(t, T_far, trusted, q)
    assert (c.reason[[398, 399]] == Reject.DUPLICATE_CONFLICT).all()
    assert c.accepted.sum() == len(t) - 2


def test_clean_keeps_the_trusted_one_of_a_conflicting_pair():
    t_ns, T, _ = synthetic(seconds=1.0, seed=12)
    t_log = np.insert(t_ns, 50, t_ns[50])
    T_log = np.insert(T, 50, np.eye(4) * 0, axis=0)
    trusted = np.ones(len(t_log), bool)
    trusted[50] = False
    t, _, ok, report = clean_samples(tracker_log(t_log, T_log, trusted))
    np.testing.assert_array_equal(t, t_ns)
    assert ok.all() and report.n_duplicate_conflicting == 1 and report.n_duplicate_kept == 0


# --------------------------------------------------------------------------------------------
# Simulated sessions


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    cfg = SimConfig(seed=21, minutes=0.4, resolution=(64, 48))
    return simulate(tmp_path_factory.mktemp("fusion") / "s", cfg).session_dir


@pytest.fixture(scope="module")
def sim_faults(tmp_path_factory) -> Path:
    cfg = SimConfig(
        seed=22, minutes=0.4, resolution=(64, 48), faults=("long_tracking_loss", "universe_shift")
    )
    return simulate(tmp_path_factory.mktemp("fusion") / "f", cfg).session_dir


def load(session: Path) -> tuple[dict, dict, dict]:
    doc = json.loads((session / "session.json").read_text())
    truth = json.loads((session / "ground_truth" / "truth.json").read_text())
    return doc, {t["role"]: t for t in doc["trackers"]}, truth


def read(session: Path, tracker: dict):
    return read_tracker_log(session / tracker["pose_log"], tracker["pose_format"])


def camera_truth(session: Path, side: str) -> dict:
    with np.load(session / "ground_truth" / f"{side}_camera.npz") as z:
        return dict(z)


def tracker_truth(session: Path, serial: str) -> dict:
    with np.load(session / "ground_truth" / "trackers" / f"{serial}.npz") as z:
        return dict(z)


def true_tracker_at(session: Path, serial: str, q: np.ndarray) -> np.ndarray:
    """The tracker's true universe pose at times ``q``, from its ground truth at every poll."""
    gt = tracker_truth(session, serial)
    t, first = np.unique(gt["true_time_ns"], return_index=True)
    T = gt["T_universe_tracker_true"][first]
    return interpolate_poses(t, T, np.ones(len(t), bool), q, max_gap_s=np.inf)[0]


@pytest.mark.parametrize("side", ["right", "left"])
def test_sim_fusion_beats_interpolation_and_the_forward_filter(sim, side):
    _, trackers, _ = load(sim)
    tr = trackers[f"{side}_gripper"]
    t, T, trusted, _ = clean_samples(read(sim, tr))
    q = camera_truth(sim, side)["t_exposure_host_ns"]
    truth = true_tracker_at(sim, tr["serial"], q)
    f = fuse_tracker(t, T, trusted, q)
    interp, ok_i = interpolate_poses(t, T, trusted, q)
    kf, ok_k = kf_forward(t, T, trusted, q)
    assert f.valid.mean() > 0.9
    common = f.valid & ok_i & ok_k

    def rmse_mm(T_q):
        return 1e3 * np.sqrt(np.mean(np.sum((T_q[common, :3, 3] - truth[common, :3, 3]) ** 2, 1)))

    ours = rmse_mm(f.T)
    assert ours < 0.5
    assert ours < 0.75 * rmse_mm(interp)
    assert ours < 0.6 * rmse_mm(kf)
    rot = angle_deg(f.T[f.valid, :3, :3], truth[f.valid, :3, :3])
    assert np.sqrt(np.mean(rot**2)) < 0.15
    # The covariances are honest to a factor of a few.
    err2 = np.sum((f.T[f.valid, :3, 3] - truth[f.valid, :3, 3]) ** 2, 1)
    assert 0.1 < err2.mean() / (3 * f.pos_cov[f.valid, 0, 0].mean()) < 10
    assert 0.1 < np.mean(np.radians(rot) ** 2) / (3 * f.rot_cov[f.valid, 0, 0].mean()) < 10


@pytest.mark.parametrize("side", ["right", "left"])
def test_sim_tcp_and_camera_poses_match_ground_truth(sim, side):
    """End to end: world from the reference, extrinsics from session.json (the simulator's own
    calibration), against the frames' true TCP and camera poses."""
    _, trackers, _ = load(sim)
    tr = trackers[f"{side}_gripper"]
    cam = camera_truth(sim, side)
    t, T, trusted, _ = clean_samples(read(sim, tr))
    world, _ = world_from_reference(read(sim, trackers["static_reference"]))
    f = fuse_tracker(t, T, trusted, cam["t_exposure_host_ns"])
    ext = tr["extrinsics"]
    g = gripper_poses(f, ext["T_tracker_tcp"], ext["T_tracker_camera"], world)
    v = g.valid
    for name in ("T_world_tcp", "T_world_camera"):
        e = np.linalg.norm(getattr(g, name)[v, :3, 3] - cam[name][v, :3, 3], axis=1)
        assert 1e3 * np.sqrt(np.mean(e**2)) < 1.0 + float(ext.get("residual_mm", 0.0))
        rot = angle_deg(getattr(g, name)[v, :3, :3], cam[name][v, :3, :3])
        assert np.sqrt(np.mean(rot**2)) < 0.2 + float(ext.get("residual_deg", 0.0))


@pytest.mark.parametrize("side", ["right", "left"])
def test_sim_outliers_are_rejected_and_normal_samples_kept(sim, side):
    _, trackers, _ = load(sim)
    tr = trackers[f"{side}_gripper"]
    t, T, trusted, report = clean_samples(read(sim, tr))
    kind = tracker_truth(sim, tr["serial"])["kind"][report.source_row]
    f = fuse_tracker(t, T, trusted, t)
    assert (kind == OUTLIER).sum() >= 3
    assert f.rejected[kind == OUTLIER].mean() >= 0.95
    assert f.rejected[kind == NORMAL].mean() < 0.005


def test_sim_long_tracking_loss_is_invalid_with_its_gap(sim_faults):
    _, trackers, truth = load(sim_faults)
    (loss,) = [x for x in truth["faults"] if x["name"] == "long_tracking_loss"]
    t, T, trusted, _ = clean_samples(read(sim_faults, trackers["right_gripper"]))
    q = camera_truth(sim_faults, "right")["t_exposure_host_ns"]
    f = fuse_tracker(t, T, trusted, q)
    ts = (q - truth["host_epoch_ns"]) * 1e-9
    inside = (ts > loss["t_start_s"]) & (ts < loss["t_end_s"])
    assert inside.sum() > 80
    assert not f.valid[inside].any()
    assert (f.gap_ms[inside] > 100).all()
    after = (ts > loss["t_end_s"] + 0.2) & (ts < loss["t_end_s"] + 1.0)
    assert f.valid[after].mean() > 0.9


def test_static_reference_gives_the_world(sim):
    _, trackers, truth = load(sim)
    world, report = world_from_reference(read(sim, trackers["static_reference"]))
    assert not world.shifted and report.shifts == []
    d = invert_T(np.asarray(truth["T_universe_world"])) @ world.T_universe_world
    assert np.linalg.norm(d[:3, 3]) < 1e-3
    assert np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()) < 0.05
    assert report.n_outliers < 0.05 * report.n_trusted


def test_universe_shift_is_detected_and_undone(sim_faults):
    _, trackers, truth = load(sim_faults)
    (shift,) = [x for x in truth["faults"] if x["name"] == "universe_shift"]
    t_shift_ns = truth["host_epoch_ns"] + int(shift["t_start_s"] * 1e9)
    ref = trackers["static_reference"]
    world, report = world_from_reference(read(sim_faults, ref))
    assert world.shifted and len(report.shifts) == 1
    assert abs(report.shifts[0]["t_ns"] - t_shift_ns) < 20_000_000
    gt = tracker_truth(sim_faults, ref["serial"])
    before = gt["true_time_ns"] < t_shift_ns
    for piece, mask in ((0, before), (1, ~before)):
        d = invert_T(gt["T_universe_tracker_true"][mask][0]) @ world.pieces[piece]
        assert np.linalg.norm(d[:3, 3]) < 1e-3
        assert np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()) < 0.05

    # Fused in the world frame, the left gripper's track runs straight through the shift.
    tr = trackers["left_gripper"]
    t, T, trusted, _ = clean_samples(read(sim_faults, tr))
    cam = camera_truth(sim_faults, "left")
    f = fuse_tracker(t, world.to_world(t, T), trusted, cam["t_exposure_host_ns"])
    g = gripper_poses(f, tr["extrinsics"]["T_tracker_tcp"], tr["extrinsics"]["T_tracker_camera"])
    near = np.abs(cam["t_exposure_host_ns"] - t_shift_ns) < 200_000_000
    assert g.valid[near].all()
    err = np.linalg.norm(g.T_world_tcp[g.valid, :3, 3] - cam["T_world_tcp"][g.valid, :3, 3], axis=1)
    assert err.max() < 3e-3
    # Fused in the universe, the same shift is a jump the fusion must not smooth over.
    u = fuse_tracker(t, T, trusted, cam["t_exposure_host_ns"])
    assert u.report.n_switches >= 1 or u.report.n_tracks >= 2


def test_world_from_a_reference_that_never_tracked():
    t_ns, T, _ = synthetic(seconds=1.0)
    world, report = world_from_reference((t_ns, T, np.zeros(len(t_ns), bool)))
    assert world is None and "no trusted" in report.problem


# --------------------------------------------------------------------------------------------
# Extrinsics


def test_gripper_poses_apply_extrinsics_and_the_lever_arm():
    t_ns, T, _ = synthetic(seconds=1.0, seed=13)
    f = fuse_tracker(t_ns, T, np.ones(len(T), bool), frames(t_ns))
    T_tcp = make_T(Rotation.from_rotvec([0.3, 0, 0]).as_matrix(), [0.0, -0.09, 0.11])
    T_cam = make_T(np.eye(3), [0.0, 0.02, -0.02])
    T_uw = make_T(Rotation.from_rotvec([0, 1.0, 0]).as_matrix(), [1.0, 0.75, -0.5])
    world, _ = world_from_reference(
        (t_ns, np.repeat(T_uw[None], len(t_ns), 0), np.ones(len(t_ns), bool))
    )
    g = gripper_poses(f, T_tcp, T_cam, world)
    np.testing.assert_allclose(g.T_world_tcp, invert_T(T_uw) @ f.T @ T_tcp, atol=1e-6)
    np.testing.assert_allclose(g.T_world_camera, invert_T(T_uw) @ f.T @ T_cam, atol=1e-6)
    np.testing.assert_allclose(
        apply_extrinsics(invert_T(T_uw), f.T, T_tcp), g.T_world_tcp, atol=1e-6, equal_nan=True
    )
    # Isotropic covariances: the lever arm o adds var_rot * (|o|^2 I - o o^T).
    o = T_tcp[:3, 3]
    lever = f.rot_cov[:, 0, 0, None, None] * (o @ o * np.eye(3) - np.outer(o, o))
    expected_trace = np.trace(f.pos_cov + lever, axis1=1, axis2=2)
    np.testing.assert_allclose(np.trace(g.tcp_pos_cov, axis1=1, axis2=2), expected_trace, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# libsurvive recordings


def test_libsurvive_adapter_reads_poses_scalar_first(tmp_path):
    path = tmp_path / "x.rec.gz"
    q_wxyz = [math.cos(0.25), 0.0, 0.0, math.sin(0.25)]  # 0.5 rad about z
    with gzip.open(path, "wt") as f:
        f.write("0.000000 OPTION v i 0\n")
        f.write(f"1.000000 T20 POSE 0.1 0.2 0.3 {' '.join(map(str, q_wxyz))}\n")
        f.write("1.005000 T20 VELOCITY 0 0 0 0 0 0\n")
        f.write("1.010000 T20 POSE 0.1 0.2 nan 1 0 0 0\n")
        f.write("1.020000 T20 POSE 0.1 0.2 0.3 2 0 0 0\n")
        f.write(f"1.030000 replay_KN1 EXTERNAL_POSE 1 2 3 {' '.join(map(str, q_wxyz))}\n")
    logs = read_libsurvive(path)
    assert set(logs) == {"T20", "replay_KN1"}
    log = logs["T20"]
    assert len(log) == 1 and len(log.problems) == 2
    assert log.host_time_ns[0] == SECOND
    np.testing.assert_allclose(log.T[0, :3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(log.T[0, :3, :3], Rotation.from_rotvec([0, 0, 0.5]).as_matrix())
    assert log.trustworthy.all()


def test_real_vive_glitches_are_rejected_and_the_motion_followed():
    needs_fixture(NAN_CRASH)
    log = read_libsurvive(NAN_CRASH)["T20"]
    assert len(log) == 7240
    t, T, trusted, _ = clean_samples(log)
    p, R = T[:, :3, 3], T[:, :3, :3]
    step_m = np.linalg.norm(np.diff(p, axis=0), axis=1)
    step_deg = angle_deg(R[:-1], R[1:])
    assert (step_deg > 10).sum() == 8 and (step_m > 0.05).sum() == 4  # as the README says
    jumps = np.flatnonzero((step_m > 0.05) | (step_deg > 10))

    q = np.arange(t[0], t[-1], 33_333_333)
    f = fuse_tracker(t, T, trusted, np.concatenate([t, q]))
    on_samples, on_frames = slice(0, len(t)), slice(len(t), None)
    # No jump is followed: at least one side of each is rejected.
    assert (f.rejected[jumps] | f.rejected[jumps + 1]).all()
    # The motion is kept: few samples lost, the path stays on the accepted samples...
    assert f.rejected.mean() < 0.05
    acc = f.accepted & f.valid[on_samples]
    dev_mm = 1e3 * np.linalg.norm(f.T[on_samples][acc, :3, 3] - p[acc], axis=1)
    assert np.median(dev_mm) < 0.5 and np.percentile(dev_mm, 99) < 3.0
    assert np.median(angle_deg(f.T[on_samples][acc, :3, :3], R[acc])) < 0.1
    # ... and once tracking is up (after the solver's start-up), every frame is valid.
    valid = f.valid[on_frames]
    first = np.argmax(valid)
    assert (q[first] - t[0]) * 1e-9 < 1.0 and valid[first:].mean() > 0.98
    # Frame to frame, the fused pose moves as a hand can (2 m/s, 5 rad/s), never jumps.
    Tf = f.T[on_frames]
    both = np.flatnonzero(valid[1:] & valid[:-1])
    assert np.linalg.norm(Tf[both + 1, :3, 3] - Tf[both, :3, 3], axis=1).max() < 0.1
    assert angle_deg(Tf[both, :3, :3], Tf[both + 1, :3, :3]).max() < 15


def test_real_still_tracker_is_one_quiet_track():
    path = FIXTURES / "haagh-tracking.rec.gz"
    needs_fixture(path)
    log = read_libsurvive(path)["replay_T20"]
    t, T, trusted, report = clean_samples(log)
    # Its equal stamps are kept as readings of one instant, and none contradicts its partner.
    assert report.n_duplicate_kept > 0 and report.n_duplicate_conflicting == 0
    f = fuse_tracker(t, T, trusted, frames(t))
    assert f.report.n_same_stamp_kept == 2 * report.n_duplicate_kept
    assert f.report.n_tracks == 1 and f.rejected.mean() < 0.01
    assert f.valid.all()


def test_fuse_a_two_minute_log():
    # Speed is measured in benchmarks/fusion.py; a test only checks that a long log fuses whole.
    t_ns, T, _ = synthetic(seconds=120.0, seed=14, rate=(160, 250))
    q = frames(t_ns)
    f = fuse_tracker(t_ns, T, np.ones(len(T), bool), q)
    assert len(T) > 20_000 and len(q) > 3500 and f.valid.all()


def test_tracking_result_values():
    # The fusion trusts Running_OK only: anything else is UNTRUSTED, whatever its pose.
    t_ns, T, _ = synthetic(seconds=1.0, seed=15)
    log = tracker_log(t_ns, T)
    result = log.tracking_result.copy()
    result[::3] = TrackingResult.Fallback_RotationOnly
    log = TrackerLog(**{**log.__dict__, "tracking_result": result})
    _, _, trusted, _ = clean_samples(log)
    assert trusted.sum() == len(t_ns) - len(t_ns[::3])

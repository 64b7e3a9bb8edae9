"""The fusion on the failure modes of real libsurvive VIVE recordings (issue 17).

Each case is generated (umi_sim.vive_failures) from smooth ground-truth motion plus the corruption
the issue describes, with a few seeds, so that no threshold fits one recording; the real
fixtures check that nothing regresses where the real thing runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from umi_ingest.fusion.config import FusionConfig, Reject
from umi_ingest.fusion.fuse import FusedTrack, clean_samples, fuse_tracker
from umi_ingest.fusion.spin import spin_samples
from umi_ingest.libsurvive import read_libsurvive
from umi_sim.vive_failures import (
    FailureCase,
    SmoothMotion,
    correction_sawtooth,
    equal_stamps,
    mocap_jitter,
    solver_spin,
    sparse_support,
)

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "vive_libsurvive"
CFG = FusionConfig()


def fuse_case(case: FailureCase):
    t, T, trusted, clean = clean_samples(case.log())
    return fuse_tracker(t, T, trusted, case.frame_t_ns), clean


def angle_deg(Ra, Rb) -> np.ndarray:
    return np.degrees((Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude())


def errors(f: FusedTrack, case: FailureCase):
    v = f.valid
    e_m = np.linalg.norm(f.T[v, :3, 3] - case.truth_frames[v, :3, 3], axis=1)
    e_rad = np.radians(angle_deg(f.T[v, :3, :3], case.truth_frames[v, :3, :3]))
    return e_m, e_rad


def valid_steps_deg(f: FusedTrack) -> np.ndarray:
    both = f.valid[1:] & f.valid[:-1]
    return angle_deg(f.T[:-1][both, :3, :3], f.T[1:][both, :3, :3])


def frame_s(case: FailureCase) -> np.ndarray:
    return (case.frame_t_ns - case.t_ns.min()) * 1e-9


# --------------------------------------------------------------------------------------------
# 1. Sparse accepted samples: no invented rotation; covariance and validity follow the support


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_support_invents_no_rotation(seed):
    case = sparse_support(seed)
    f, _ = fuse_case(case)
    truth_steps = angle_deg(case.truth_frames[:-1, :3, :3], case.truth_frames[1:, :3, :3])
    assert truth_steps.max() < 12.0  # the motion itself never turns 20 deg in a frame
    assert valid_steps_deg(f).max() <= 20.0
    e_m, e_rad = errors(f, case)
    sig_p = np.sqrt(3 * f.pos_cov[f.valid, 0, 0])
    sig_r = np.sqrt(3 * f.rot_cov[f.valid, 0, 0])
    # Every valid frame's error within four of its reported sigmas (plus the nominal noise).
    assert (e_rad <= 4 * sig_r + CFG.rot_noise_rad).all()
    assert (e_m <= 4 * sig_p + CFG.pos_noise_m).all()
    # The burst's corrupt samples never count as support.
    assert f.rejected[case.corrupt].mean() > 0.99
    # Away from the burst, everything is as before.
    s = frame_s(case)
    assert f.valid[(s < 1.9) | (s > 3.6)].mean() > 0.99


def test_covariance_grows_with_the_gap_to_support_on_both_sides():
    rng = np.random.default_rng(3)
    motion = SmoothMotion(3)
    t = np.cumsum(rng.uniform(0.004, 0.006, 700))
    t = t[t < 3.0]
    t = t[(t < 1.5) | (t > 1.59)]  # one 90 ms hole, inside max_gap_s
    T = motion.T(t)
    q_s = np.array([1.0, 1.5 + 0.045, 2.0])  # dense, the hole's middle, dense
    f = fuse_tracker(np.round(t * 1e9).astype(np.int64), T, np.ones(len(t), bool), q_s * 1e9)
    assert f.valid.all()
    sig_deg = np.degrees(np.sqrt(f.rot_cov[:, 0, 0]))
    sig_mm = 1e3 * np.sqrt(f.pos_cov[:, 0, 0])
    # 45 ms from support on both sides: at least the support bound (as 3 sigma per axis).
    chord = 0.5 * 0.045 * 0.045
    assert sig_deg[1] >= math.degrees(CFG.max_ang_accel_radps2 * chord / 3) * 0.99
    assert sig_mm[1] >= 1e3 * CFG.max_accel_mps2 * chord / 3 * 0.99
    assert sig_deg[1] > 10 * max(sig_deg[0], sig_deg[2])
    assert f.gap_ms[1] > 85


def test_a_fused_rate_no_wrist_reaches_invalidates_the_span():
    # Samples every 5 ms of a rotation that speeds up to 5000 deg/s and back: the filter follows
    # it (its steps are consistent), but no hand-held gripper turns like that.
    t = np.arange(0.0, 3.0, 0.005)
    w = np.radians(5000.0) * np.exp(-(((t - 1.5) / 0.1) ** 2))
    angle = np.cumsum(w) * 0.005
    R = Rotation.from_rotvec(angle[:, None] * [0.0, 0.0, 1.0])
    T = make_T(R.as_matrix(), np.tile([0.3, 0.1, 1.0], (len(t), 1)))
    q = np.arange(0.05, 2.95, 1 / 30.0)
    f = fuse_tracker(np.round(t * 1e9).astype(np.int64), T, np.ones(len(t), bool), q * 1e9)
    w_q = np.radians(5000.0) * np.exp(-(((q - 1.5) / 0.1) ** 2))
    assert not f.valid[w_q > CFG.max_ang_speed_radps].any()
    assert f.valid[w_q < np.radians(300.0)].all()


# --------------------------------------------------------------------------------------------
# 2. Solver spins: a constant step per update whatever the interval


@pytest.mark.parametrize("step_deg", [9.0, 18.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_solver_spin_is_detected_and_rejected(seed, step_deg):
    case = solver_spin(seed, step_deg=step_deg)
    f, _ = fuse_case(case)
    spin = (f.reason & Reject.SPIN) != 0
    assert spin[case.corrupt].mean() > 0.9
    assert not spin[~case.corrupt].any()
    e_m, e_rad = errors(f, case)
    assert np.degrees(e_rad).max() < 1.0 and e_m.max() < 0.002
    assert valid_steps_deg(f).max() <= 20.0


def test_a_real_fast_turn_at_irregular_intervals_is_no_spin():
    # 600 deg/s about one axis for 1.5 s at 2-14 ms intervals: steps of 1.2-8.4 deg that scale
    # with the interval, unlike a spin's.
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.002, 0.014, 400))
    t = t[t < 1.5]
    R = Rotation.from_rotvec(np.radians(600.0) * t[:, None] * [0.0, 0.6, 0.8])
    R = Rotation.from_rotvec(rng.normal(0, np.radians(0.05), (len(t), 3))) * R
    assert not spin_samples(t, R.as_quat(), np.ones(len(t), bool), CFG).any()


# --------------------------------------------------------------------------------------------
# 3. Correction sawtooth: a larger, honest covariance instead of no pose


@pytest.mark.parametrize("seed", [0, 1])
def test_correction_sawtooth_stays_valid_with_an_honest_covariance(seed):
    case = correction_sawtooth(seed)
    f, _ = fuse_case(case)
    s = frame_s(case)
    assert f.valid.mean() >= 0.9
    assert f.valid[s > 1.0].mean() >= 0.9
    assert f.valid[(s > 3.0) & (s < 4.5)].mean() >= 0.9  # still, and the sawtooth goes on
    e_m, _ = errors(f, case)
    assert np.percentile(e_m, 99) < 0.011  # no worse than the sawtooth's own amplitude
    # Honest: the reported sigma (3 axes) covers the error for most frames, and is not tiny.
    sig = np.sqrt(3 * f.pos_cov[f.valid, 0, 0])
    late = s[f.valid] > 1.2
    assert (e_m[late] <= 3 * sig[late]).mean() > 0.9
    assert np.median(sig[late]) > 0.001
    assert valid_steps_deg(f).max() <= 20.0


# --------------------------------------------------------------------------------------------
# 4. Equal stamps at kHz: both rows kept, unless they contradict beyond any noise


def test_equal_stamps_are_kept_as_two_readings():
    case = equal_stamps(0)
    n_same = int((np.diff(case.t_ns) == 0).sum())
    f, clean = fuse_case(case)
    assert n_same > 0.03 * len(case.t_ns)
    assert clean.n_duplicate_conflicting == 0 and clean.n_duplicate_kept == n_same
    assert clean.n_samples == len(case.t_ns)
    conflict = (f.reason & Reject.DUPLICATE_CONFLICT) != 0
    assert conflict.sum() == 4  # the two pairs with a 20 cm wrong solution, both rows of each
    assert f.accepted.sum() == len(case.t_ns) - 4
    assert f.valid.all()
    e_m, e_rad = errors(f, case)
    assert np.percentile(e_m, 99) < 0.0005 and np.degrees(e_rad).max() < 0.1


# --------------------------------------------------------------------------------------------
# 5. Mocap-like jitter: no track switches without a jump, no invalid frame outside dropouts


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_mocap_jitter_causes_no_switches_and_no_invalid_frames(seed):
    case = mocap_jitter(seed)
    f, _ = fuse_case(case)
    assert f.report.n_switches <= 1  # 30 s; the issue saw 15-20 per 100 s
    s = frame_s(case)
    near = s < 0.1  # a track confirms over its first samples
    inside = np.zeros(len(s), dtype=bool)
    for a, b in case.dropouts_s:
        near |= (s > a - 0.05) & (s < b + 0.05)
        inside |= (s > a + 0.1) & (s < b - 0.1)
    assert f.valid[~near].all()
    assert not f.valid[inside].any()
    e_m, e_rad = errors(f, case)
    assert np.percentile(e_m, 99) < 0.003 and np.percentile(np.degrees(e_rad), 99) < 1.0


# --------------------------------------------------------------------------------------------
# The real recordings


def real(name: str, device: str):
    path = FIXTURES / name
    if not path.exists():
        pytest.skip(f"real VIVE fixture {name} not found at {FIXTURES} (../shared/fixtures)")
    t, T, trusted, _ = clean_samples(read_libsurvive(path)[device])
    frames = np.arange(t[0], t[-1], 33_333_333)
    return t, T, fuse_tracker(t, T, trusted, frames)


@pytest.mark.parametrize(
    "name, device, min_valid",
    [("nan_crash_windows.rec.gz", "T20", 0.98), ("haagh-tracking.rec.gz", "replay_T20", 1.0)],
)
def test_real_handheld_and_still_trackers_valid_steps_are_supported(name, device, min_valid):
    t, T, f = real(name, device)
    assert f.valid.mean() >= min_valid
    assert not (f.reason & (Reject.SPIN | Reject.DUPLICATE_CONFLICT)).any()
    # Every valid frame-to-frame rotation step is one the accepted samples between them make.
    q = f.query_t_ns
    both = np.flatnonzero(f.valid[1:] & f.valid[:-1])
    steps = angle_deg(f.T[both, :3, :3], f.T[both + 1, :3, :3])
    R_acc, t_acc = T[f.accepted, :3, :3], t[f.accepted]
    for j, step in zip(both.tolist(), steps.tolist(), strict=True):
        if step <= 5.0:
            continue
        a, b = np.searchsorted(t_acc, [q[j], q[j + 1]])
        raw = angle_deg(R_acc[max(a - 1, 0)], R_acc[min(b, len(t_acc) - 1)])
        assert step <= raw + 5.0

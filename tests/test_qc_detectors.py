"""QC detectors: each fault injected at known frames is flagged there; clean data is not.

Pose faults are injected into the arrays of a real ingested episode, image faults into its decoded
frames (``frame_hook``), so the detectors run exactly as on files. Real VIVE poses from libsurvive
(``../shared/fixtures``) check the jump detector against real glitches and a real noise floor.
"""

from __future__ import annotations

import copy
import dataclasses
import gzip
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate import detect_gripper, detect_image, detect_pose, detect_swap
from curate.detect import catalog_flags, check_episode, detect
from curate.episode_view import EpisodeView
from schemas import catalog
from schemas import qc as Q

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "vive_libsurvive"


@pytest.fixture(scope="module")
def episode_path(sim_episodes) -> Path:
    """The longest episode of the shared session."""
    rows = catalog.read_rows(sim_episodes[1] / catalog.EPISODES_FILE)
    row = max(rows, key=lambda r: r["frames"])
    return sim_episodes[1] / row["path"]


@pytest.fixture(scope="module")
def decoded(episode_path) -> EpisodeView:
    """The episode with both cameras decoded and measured once for the whole module."""
    v = EpisodeView.open(episode_path)
    for side in v.episode.cameras:
        v.images(side)
    return v


def fresh(path: Path, hook=None, images: EpisodeView | None = None, skip=()) -> EpisodeView:
    """A new view (arrays to damage); with ``images``, its image statistics reused (but those of
    the cameras in ``skip``, decoded again through ``hook``)."""
    v = EpisodeView.open(path, frame_hook=hook)
    if images is not None:
        v._images = {c: im for c, im in images._images.items() if c not in skip}
    return v


def spans(flags, name):
    return [(f.frame_start, f.frame_end) for f in flags if f.detector == name]


def overlaps(found, s, e):
    return any(a < e and b > s for a, b in found)


def test_pose_detectors_find_injected_faults(episode_path):
    clean = fresh(episode_path)
    for fn in (
        detect_pose.tracking_loss,
        detect_pose.pose_jump,
        detect_pose.jitter,
        detect_pose.yaw,
    ):
        assert fn(clean) == [], fn.__name__
    n = clean.n
    k = n // 2
    v = fresh(episode_path)
    arm = v.episode.arms["right"]
    arm.T_world_tcp[k:, :3, 3] += [0.04, 0.0, 0.0]  # a 4 cm step that survived fusion
    assert overlaps(spans(detect_pose.pose_jump(v), "pose_jump"), k - 1, k + 1)

    # Fusion's own verdict, recorded in the episode (format 1.1): frames it found unsupported.
    v = fresh(episode_path)
    rec = v.episode.arms["left"].fusion
    assert rec is not None and not rec.unsupported.any()
    rec.unsupported[k : k + 3] = True
    v.episode.arms["left"].pose_valid[k : k + 3] = False
    found = [f for f in detect_pose.pose_jump(v) if "unsupported" in f.reason]
    assert [(f.frame_start, f.frame_end) for f in found] == [(k, k + 3)]
    assert "raw samples there" in found[0].reason

    v = fresh(episode_path)
    v.episode.arms["left"].pose_valid[k : k + 20] = False
    assert spans(detect_pose.tracking_loss(v), "tracking_loss") == [(k, k + 20)]

    v = fresh(episode_path)
    rng = np.random.default_rng(5)
    v.episode.arms["right"].T_world_tcp[k : k + 45, :3, 3] += rng.normal(0, 0.004, (45, 3))
    assert overlaps(spans(detect_pose.jitter(v), "jitter"), k, k + 45)

    v = fresh(episode_path)
    T = v.episode.arms["left"].T_world_tcp
    turn = Rotation.from_rotvec(v.world_up() * np.deg2rad(70)).as_matrix()
    T[k : k + 15, :3, :3] = turn @ T[k : k + 15, :3, :3]
    found = spans(detect_pose.yaw(v), "yaw")
    assert found and all(k <= a and b <= k + 15 for a, b in found)

    # Rolling about the approach axis (pouring) for a third of the episode is no yaw mistake,
    # though the whole rotation twists far about the vertical.
    v = fresh(episode_path)
    T = v.episode.arms["left"].T_world_tcp
    a, b = n // 3, 2 * n // 3
    roll = Rotation.from_rotvec([0, 0, np.deg2rad(95)]).as_matrix()
    T[a:b, :3, :3] = T[a:b, :3, :3] @ roll
    assert detect_pose.yaw(v) == []


def test_image_detectors_find_injected_faults(episode_path, decoded):
    clean = decoded
    for fn in (detect_image.motion_blur, detect_image.exposure, detect_image.frozen_frames):
        assert fn(clean) == [], fn.__name__
    n = clean.n
    blur, over = (20, 40), (60, 75)
    # Freeze where the right gripper moves (a still camera may legitimately repeat its image).
    moved = Q.moved(clean.episode.arms["right"].T_world_tcp)
    k0 = next(k for k in range(80, n - 10) if moved[k : k + 10].all())
    frozen = (k0, k0 + 10)
    frozen_img = {}

    def hook(side, k, rgb):
        if side != "right":
            return rgb
        if blur[0] <= k < blur[1]:
            return cv2.GaussianBlur(rgb, (0, 0), 8)
        if over[0] <= k < over[1]:
            return np.clip(rgb.astype(np.float32) * 3, 0, 255).astype(np.uint8)
        if frozen[0] <= k < frozen[1]:
            return frozen_img.setdefault("img", rgb)
        return rgb

    v = fresh(episode_path, hook, images=decoded, skip=("right",))  # decodes the right camera
    assert spans(detect_image.motion_blur(v), "motion_blur") == [blur]
    assert spans(detect_image.exposure(v), "exposure") == [over]
    found = spans(detect_image.frozen_frames(v), "frozen_frames")
    assert len(found) == 1 and overlaps(found, *frozen), found
    # The swap detector finds a good rig consistent, whatever the image faults.
    assert detect_swap.swapped_grippers(v) == []
    assert detect_swap.swap_evidence(v)["verdict"] == "consistent"


def test_swapped_grippers(episode_path, decoded):
    ev = detect_swap.swap_evidence(decoded)
    assert ev["verdict"] == "consistent"
    moving = [c for c, d in ev["cameras"].items() if d["moving_frames"] >= 15]
    assert moving and all(ev["cameras"][c]["explained"][c] > 0.6 for c in moving)
    v = fresh(episode_path, images=decoded)
    arms = v.episode.arms
    arms["right"], arms["left"] = arms["left"], arms["right"]
    cal = v.episode.metadata["umi.calibration"]
    for key in ("T_tracker_tcp", "T_tracker_camera"):
        cal[f"right.{key}"], cal[f"left.{key}"] = cal[f"left.{key}"], cal[f"right.{key}"]
    flags = detect_swap.swapped_grippers(v)
    assert [f.detector for f in flags] == ["swapped_grippers"]
    assert detect_swap.swap_evidence(v)["verdict"] == "swapped"
    # Without image motion there is no evidence either way: undecided, no flag.
    still = fresh(episode_path, images=decoded)
    still._images = {
        c: dataclasses.replace(im, flow_px=np.zeros_like(im.flow_px))
        for c, im in still._images.items()
    }
    assert detect_swap.swap_evidence(still)["verdict"] == "undecided"
    assert detect_swap.swapped_grippers(still) == []


def test_tag_detection_and_stuck_gripper(episode_path):
    v = fresh(episode_path)
    assert detect_gripper.tag_detection(v) == []
    k = v.n // 3
    v.episode.arms["right"].width_gap_ms[k : k + 40] = 120.0
    found = spans(detect_gripper.tag_detection(v), "tag_detection")
    assert found and overlaps(found, k, k + 40) and all(k <= a and b <= k + 40 for a, b in found)

    res = check_episode(fresh(episode_path), ["tracking_loss"])
    assert catalog_flags({"a": res.features}) == {}
    stuck = copy.deepcopy(res.features)
    for g in stuck["gripper"].values():
        g["width_p1_m"] = g["width_p99_m"] = 0.08
    flagged = catalog_flags({"a": stuck})
    assert [f.detector for f in flagged["a"]] == ["gripper_stuck", "gripper_stuck"]


def test_duplicate_recording_across_sessions(sim_episodes, tmp_path):
    folder = tmp_path / "eps"
    shutil.copytree(sim_episodes[1], folder)
    src = sorted(folder.glob("*.mcap"))[0]
    shutil.copy(src, folder / "copy-of-it_ep0000.mcap")  # the same file under another name
    report = detect([folder], ["tracking_loss"])
    dup = {e: [f for f in fl if f.detector == "duplicate"] for e, fl in report.flags.items()}
    assert sum(len(v) for v in dup.values()) == 1
    rows = catalog.read_rows(folder / catalog.QC_FLAGS_FILE)
    assert [r["detector"] for r in rows].count("duplicate") == 1
    # Re-checking only the original keeps the copy's flag (stored features), never doubles it.
    detect([src], ["tracking_loss"])
    rows = catalog.read_rows(folder / catalog.QC_FLAGS_FILE)
    assert [r["detector"] for r in rows].count("duplicate") == 1


def _libsurvive_poses(name: str, device: str):
    t, T = [], []
    with gzip.open(FIXTURES / name, "rt") as f:
        for line in f:
            parts = line.split()
            if (
                len(parts) == 10
                and parts[1] in (device, f"replay_{device}")
                and parts[2] in ("POSE", "EXTERNAL_POSE")
            ):
                x, y, z, qw, qx, qy, qz = map(float, parts[3:])
                M = np.eye(4)
                M[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
                M[:3, 3] = [x, y, z]
                t.append(float(parts[0]))
                T.append(M)
    t, T = np.array(t), np.array(T)
    # Nearest pose at 30 Hz, as an episode samples its tracker at the camera's frames.
    grid = np.arange(t[0], t[-1], 1 / 30)
    return T[np.clip(np.searchsorted(t, grid), 0, len(t) - 1)]


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="real fixtures (../shared/fixtures) not present")
def test_jump_detector_on_real_vive_poses():
    glitchy = _libsurvive_poses("nan_crash_windows.rec.gz", "T20")
    dp, dr = detect_pose._step_residuals(glitchy, np.ones(len(glitchy), bool))
    assert ((dp > Q.JUMP_M) | (dr > Q.FLIP_DEG)).sum() >= 3
    # The two nearly still devices of the other recording: the real noise floor raises nothing.
    for device in ("T20", "KN0"):
        still = _libsurvive_poses("haagh-tracking.rec.gz", device)
        ok = np.ones(len(still), bool)
        dp, dr = detect_pose._step_residuals(still, ok)
        assert dp.max() < Q.JUMP_M and dr.max() < Q.FLIP_DEG
        assert np.nanmax(Q.jitter_per_frame(still, ok, 30.0)) < Q.JITTER_MAX_MM


def _reach_and_stop(n: int, fps: float, seed: int) -> np.ndarray:
    """A synthetic TCP track (N, 4, 4): reaches at up to 1 m/s that start and stop abruptly (a
    kink in position at every start and stop), with still holds between them."""
    rng = np.random.default_rng(seed)
    v = np.zeros((n, 3))
    k = 0
    while k < n:
        hold, move = rng.integers(5, 20), rng.integers(10, 40)
        v[k + hold : k + hold + move] = rng.uniform(-1.0, 1.0, 3)
        k += hold + move
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.cumsum(v, axis=0) / fps
    return T


@pytest.mark.parametrize(
    ("sigma_mm", "frames"),
    [(0.0, 0), (0.3, 10_000), (4.0, 45), (4.0, 10), (2.6, 30), (2.1, 200), (1.6, 200), (6.0, 12)],
)
def test_ingest_and_curate_agree_on_jitter(episode_path, sigma_mm, frames):
    """Ingest's jitter_mm is over the bound exactly when curate's detector flags a span: on a
    clean track of abrupt starts and stops (neither flags it) and with noise bursts below, near
    and above the bound, shorter and longer than JITTER_MIN_S."""
    from umi_ingest.output.qc import jitter_mm

    v = fresh(episode_path)
    n, fps = v.n, v.fps
    rng = np.random.default_rng(int(sigma_mm * 10) + frames)
    for i, arm in enumerate(v.episode.arms.values()):
        arm.T_world_tcp[:] = _reach_and_stop(n, fps, seed=i)
        arm.pose_valid[:] = True
    arm = v.episode.arms["right"]
    a = n // 3
    b = min(n, a + frames)
    arm.T_world_tcp[a:b, :3, 3] += rng.normal(0, sigma_mm * 1e-3, (b - a, 3))
    flagged = bool(detect_pose.jitter(v))
    ingest = max(jitter_mm(x.T_world_tcp, x.pose_valid, fps) for x in v.episode.arms.values())
    assert (ingest > Q.JITTER_MAX_MM) == flagged
    if sigma_mm == 0.0:
        assert not flagged and ingest < Q.JITTER_MAX_MM / 2  # abrupt starts and stops: no jitter
    if sigma_mm >= 4.0 and frames >= 2 * Q.jitter_min_frames(fps):
        assert flagged


def test_catalog_jitter_is_the_detectors_measure_on_the_written_poses(sim_episodes):
    """The catalog's jitter_mm, computed by ingest from its own arrays, is what curate measures
    on the poses read back from the episode file, and they flag the same episodes."""
    for row in catalog.read_rows(sim_episodes[1] / catalog.EPISODES_FILE):
        v = EpisodeView.open(sim_episodes[1] / row["path"])
        held = max(
            Q.jitter_held_mm(Q.jitter_per_frame(a.T_world_tcp, a.pose_valid, v.fps), v.fps)
            for a in v.episode.arms.values()
        )
        assert row["jitter_mm"] == pytest.approx(held, abs=1e-6)
        assert (Q.JITTER in row["qc_flags"]) == bool(detect_pose.jitter(v))


def test_held_jitter_is_the_largest_level_held_for_the_minimum_duration():
    fps = 30.0
    k = Q.jitter_min_frames(fps)
    j = np.zeros(100)
    j[10 : 10 + k] = 5.0  # held exactly k frames at 5
    j[50 : 50 + k - 1] = 9.0  # higher, but one frame short
    j[70] = np.nan
    assert Q.jitter_held_mm(j, fps) == 5.0
    assert Q.jitter_spans(j, fps) == [(10, 10 + k)]
    assert Q.jitter_held_mm(np.full(k - 1, 9.0), fps) == 0.0  # shorter than the minimum


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="real fixtures (../shared/fixtures) not present")
def test_real_vive_tracks_fused_at_frame_times_raise_no_jitter():
    """Real libsurvive poses fused at 30 Hz frame times as ingest fuses them: the two nearly still
    devices and the handheld tracker (real hand motion, glitches rejected) hold far under the
    bound, so neither ingest nor curate flags them (schemas/catalog_v1.md, Jitter)."""
    from umi_ingest.fusion.fuse import clean_samples, fuse_tracker
    from umi_ingest.libsurvive import read_libsurvive
    from umi_ingest.output.qc import jitter_mm

    tracks = {
        ("haagh-tracking.rec.gz", "replay_T20"): 0.25,  # still
        ("haagh-tracking.rec.gz", "replay_KN0"): 0.5,  # still
        ("nan_crash_windows.rec.gz", "T20"): 0.75,  # handheld
    }
    for (name, device), share in tracks.items():
        t, T, trusted, _ = clean_samples(read_libsurvive(FIXTURES / name)[device])
        frames = np.arange(t[0], t[-1], 33_333_333)
        fused = fuse_tracker(t, T, trusted, frames)
        fps = Q.frame_rate_hz(frames)
        j = Q.jitter_per_frame(fused.T, fused.valid, fps)
        assert Q.jitter_spans(j, fps) == [], (name, device)
        assert jitter_mm(fused.T, fused.valid, fps) < share * Q.JITTER_MAX_MM, (name, device)

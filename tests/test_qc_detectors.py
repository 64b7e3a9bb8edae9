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
        # Abrupt starts and stops: no jitter. These turn by up to 1.7 m/s within one frame (5 g,
        # beyond a hand), which leaks power above JITTER_BAND_HZ (~1-1.5 mm read); the same
        # reaches with 0.1 s ramps read 0.3-0.4 mm.
        assert not flagged and ingest < Q.JITTER_MAX_MM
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


PHOTOS = FIXTURES.parent / "aruco_photos"


def _photo_stats(frames) -> detect_image.ImageStats:
    """Image statistics of a list of frames, measured as ``curate.image_pass`` measures them."""
    from curate.image_pass import frame_measures

    n = len(frames)
    cols = {k: np.full(n, np.nan) for k in ("sharpness", "brightness", "saturated", "p99")}
    for k, rgb in enumerate(frames):
        for name, value in frame_measures(
            Q.qc_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        ).items():
            cols[name][k] = value
    empty = np.full((n, 1, 2), np.nan)
    return detect_image.ImageStats(
        **cols,
        change=np.full(n, np.nan),
        dhash=np.zeros(n, np.uint64),
        flow_px=np.full(n, np.nan),
        flow_x=empty,
        flow_u=empty,
    )


def _blur_to(rgb, ratio: float, angle: float = 0.7):
    """``rgb`` motion-blurred until its Laplacian variance is ``ratio`` of its own."""
    from umi_sim.render import _motion_blur

    def sharp(img):
        return cv2.Laplacian(Q.qc_image(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)), cv2.CV_32F).var()

    target, lo, hi = ratio * sharp(rgb), 0.0, 0.3 * rgb.shape[1]
    for _ in range(14):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if sharp(_motion_blur(rgb, mid, angle)) > target else (lo, mid)
    return _motion_blur(rgb, hi, angle)


@pytest.mark.skipif(not PHOTOS.is_dir(), reason="real fixtures (../shared/fixtures) not present")
def test_blur_detector_on_real_photos_near_threshold():
    """A clip of a real webcam photo (sub-pixel shifts): ten frames blurred to just above the
    threshold's sharpness are not flagged, just below are; ten frames a stop darker are no blur
    (the Laplacian alone falls to 25 % there), and over-exposed ones are the exposure's."""
    rng = np.random.default_rng(1)
    rgb = cv2.cvtColor(cv2.imread(str(PHOTOS / "img_01.jpg")), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    clip = [
        cv2.warpAffine(rgb, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h))
        for dx, dy in rng.uniform(-0.5, 0.5, (30, 2))
    ]
    mid = range(10, 20)

    def spans_with(fn):
        frames = [fn(c) if k in mid else c for k, c in enumerate(clip)]
        return detect_image.blurred_spans(detect_image.blur_ratio(_photo_stats(frames)))

    assert spans_with(lambda c: c) == []
    assert spans_with(lambda c: _blur_to(c, detect_image.BLUR_RATIO / 0.8)) == []
    assert spans_with(lambda c: _blur_to(c, detect_image.BLUR_RATIO * 0.8)) == [(10, 20)]
    darker = [cv2.convertScaleAbs(c, alpha=0.5) if k in mid else c for k, c in enumerate(clip)]
    raw = _photo_stats(darker).sharpness
    assert np.median(raw[10:20]) < 0.3 * np.median(raw[:10])  # the old measure: at the threshold
    assert spans_with(lambda c: cv2.convertScaleAbs(c, alpha=0.5)) == []
    # Exposure near its bounds (this photo is taken a third of a stop above mid-grey): an eighth
    # of a stop brighter (mean just under 160) and one stop darker are fine, a quarter stop
    # brighter (mean 172, highlights clipped) and two and a half stops darker are not.
    cases = [(1.0, False, False), (2**0.125, False, False), (2**0.25, True, False)]
    cases += [(0.5, False, False), (2**-2.5, False, True)]
    for gain, over, under in cases:
        o, u = detect_image.exposure_masks(_photo_stats([cv2.convertScaleAbs(rgb, alpha=gain)]))
        assert (bool(o[0]), bool(u[0])) == (over, under), gain
    brighter = _photo_stats(
        [cv2.convertScaleAbs(c, alpha=3.0) if k in mid else c for k, c in enumerate(clip)]
    )
    assert detect_image.exposure_masks(brighter)[0][10:20].all()
    assert detect_image.blurred_spans(detect_image.blur_ratio(brighter)) == []


def test_exposure_faults_are_not_blur(episode_path, decoded):
    """On a simulated camera: frames a stop and a half darker (not under-exposed) and frames
    clipped by over-exposure raise no motion-blur flag; real blur still does."""
    dark, over, blur = (20, 40), (60, 75), (100, 115)

    def hook(side, k, rgb):
        if side != "right":
            return rgb
        if dark[0] <= k < dark[1]:
            return cv2.convertScaleAbs(rgb, alpha=2**-1.5)
        if over[0] <= k < over[1]:
            return cv2.convertScaleAbs(rgb, alpha=3.0)
        if blur[0] <= k < blur[1]:
            return cv2.GaussianBlur(rgb, (0, 0), 8)
        return rgb

    v = fresh(episode_path, hook, images=decoded, skip=("right",))
    assert spans(detect_image.motion_blur(v), "motion_blur") == [blur]
    assert spans(detect_image.exposure(v), "exposure") == [over]


def _synthetic(episode_path) -> EpisodeView:
    """The shared episode with both arms on a synthetic track (reaches that start and stop
    abruptly, the approach axis level: a heading is defined everywhere)."""
    v = fresh(episode_path)
    up = v.world_up()
    level = Rotation.align_vectors(
        [[1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0]], [[0, 0, 1.0]]
    )[0]
    for i, arm in enumerate(v.episode.arms.values()):
        arm.T_world_tcp[:] = _reach_and_stop(v.n, v.fps, seed=i)
        arm.T_world_tcp[:, :3, :3] = level.as_matrix()
        arm.pose_valid[:] = True
    return v


@pytest.mark.parametrize("x", [0.9, 1.1])
def test_pose_detectors_near_threshold(episode_path, x):
    """Faults at 0.9x of a detector's threshold are not flagged, at 1.1x they are."""
    base = _synthetic(episode_path)
    assert not any(
        fn(base) for fn in (detect_pose.tracking_loss, detect_pose.pose_jump, detect_pose.yaw)
    )
    k, above = base.n // 2, x > 1

    v = copy.deepcopy(base)
    loss = int(round(x * detect_pose.LOSS_MIN_S * v.fps))
    v.episode.arms["right"].pose_valid[k : k + loss] = False
    assert bool(detect_pose.tracking_loss(v)) == above

    v = copy.deepcopy(base)
    v.episode.arms["right"].T_world_tcp[k:, :3, 3] += np.array([0.6, 0.0, 0.8]) * x * Q.JUMP_M
    assert bool(detect_pose.pose_jump(v)) == above

    v = copy.deepcopy(base)
    T = v.episode.arms["left"].T_world_tcp
    turn = Rotation.from_rotvec(v.world_up() * np.deg2rad(x * detect_pose.YAW_DEG)).as_matrix()
    T[k : k + 15, :3, :3] = turn @ T[k : k + 15, :3, :3]
    assert bool(detect_pose.yaw(v)) == above


@pytest.mark.parametrize("x", [0.8, 1.2])
def test_gripper_and_catalog_detectors_near_threshold(episode_path, x):
    """Finger tags missed in 0.8x / 1.2x of the 10 % an episode may miss (scattered: no window
    under 50 %); a session's width spanning 3 mm / x; a copy's path 5 mm / x away."""
    from curate import detect_duplicate

    above = x > 1
    v = fresh(episode_path)
    gap = v.episode.arms["right"].width_gap_ms
    assert detect_gripper.tag_detection(v) == [] and not np.nan_to_num(gap).any()
    missed = np.arange(v.n)[:: int(round(1 / (x * (1 - Q.TAG_DETECTION_MIN))))]
    gap[missed] = 1000.0 / v.fps
    assert (missed.size / v.n > 1 - Q.TAG_DETECTION_MIN) == above  # the share meant
    assert bool(detect_gripper.tag_detection(v)) == above

    res = check_episode(fresh(episode_path), ["tracking_loss"])
    stuck = copy.deepcopy(res.features)
    for g in stuck["gripper"].values():
        g["width_p1_m"], g["width_p99_m"] = 0.05, 0.05 + detect_gripper.STUCK_SPAN_M / x
    assert bool(catalog_flags({"a": stuck})) == above

    twin = copy.deepcopy(res.features)
    twin["session_id"], twin["input_hash"] = "another", "another"  # not the same file
    off = detect_duplicate.TRACE_RMS_M / x
    twin["trace"] = {
        s: [None if p is None else [p[0] + off, p[1], p[2]] for p in pts]
        for s, pts in twin["trace"].items()
    }
    assert bool(detect_duplicate.duplicates({"a": res.features, "b": twin})) == above


def _shake(v: EpisodeView, noise_mm: float, seed: int = 5, size: float = 1.0) -> EpisodeView:
    """Both hands shaking an object at 5 Hz, +-2 cm and +-10 deg (about 20 m/s^2 and 2000 deg/s^2,
    a deliberate human motion), while carrying it at 0.3 m/s, under white tracker noise of 3-D
    RMS ``noise_mm``; ``size`` scales the shake (0: still, the same noise)."""
    rng = np.random.default_rng(seed)
    t = np.arange(v.n) / v.fps
    phase = 2 * np.pi * 5.0 * t
    shake = size * np.sin(phase)
    for arm in v.episode.arms.values():
        p = np.zeros((v.n, 3))
        p[:, 0] = 0.02 * shake
        p[:, 1] = 0.3 * t
        p[:, 2] = 0.01 * size * np.sin(phase + 1.0)
        p += rng.normal(0, noise_mm * 1e-3 / np.sqrt(3), (v.n, 3))
        rot = Rotation.from_rotvec(np.outer(np.deg2rad(10.0) * shake, [0.0, 1.0, 0.0]))
        arm.T_world_tcp[:, :3, 3] = p
        arm.T_world_tcp[:, :3, :3] = rot.as_matrix()
        arm.pose_valid[:] = True
        arm.fusion = None
    return v


@pytest.mark.parametrize("noise_mm", [0.5, 1.0])
def test_a_shake_is_neither_jitter_nor_a_jump(episode_path, noise_mm):
    """A 5 Hz, +-2 cm shake with real tracker noise (0.5 mm: the still Index controller of
    vive_libsurvive; 1 mm: its handheld tracker) steps its full 2 cm off the median steps around
    it and leaves 3 mm to a 0.3 s quadratic, yet it is smooth motion: neither detector flags it,
    and ingest's jitter_mm reads the noise as on a hand held still."""
    from umi_ingest.output.qc import jitter_mm

    v = _shake(fresh(episode_path), noise_mm)
    assert not detect_pose.jitter(v)
    assert not detect_pose.pose_jump(v)
    arm = v.episode.arms["right"]
    still = _shake(fresh(episode_path), noise_mm, size=0.0).episode.arms["right"]
    shaking_mm = jitter_mm(arm.T_world_tcp, arm.pose_valid, v.fps)
    assert shaking_mm < jitter_mm(still.T_world_tcp, still.pose_valid, v.fps) + 0.1
    # What the median steps alone would have called it: the case this guards.
    steps = np.linalg.norm(np.diff(arm.T_world_tcp[:, :3, 3], 2, axis=0), axis=1)
    assert steps.max() > Q.JUMP_M


def test_jitter_and_jumps_on_a_shake_are_still_found(episode_path):
    """Noise just over the bound (1.2x, 1.5 s) and a glitch of 1.5x JUMP_M are flagged on the
    shaking hand as on a still one: the shake hides neither."""
    base = _shake(fresh(episode_path), 0.5)
    k = base.n // 3
    v = copy.deepcopy(base)
    rng = np.random.default_rng(9)
    burst = int(1.5 * v.fps)
    sigma = 1.2 * Q.JITTER_MAX_MM * 1e-3 / np.sqrt(3)
    v.episode.arms["right"].T_world_tcp[k : k + burst, :3, 3] += rng.normal(0, sigma, (burst, 3))
    found = spans(detect_pose.jitter(v), "jitter")
    assert found and all(k - 1 <= a and b <= k + burst + 1 for a, b in found)
    assert not detect_pose.pose_jump(v)
    v = copy.deepcopy(base)
    v.episode.arms["left"].T_world_tcp[k:, :3, 3] += np.array([0.0, 0.6, 0.8]) * 1.5 * Q.JUMP_M
    assert overlaps(spans(detect_pose.pose_jump(v), "pose_jump"), k - 1, k + 1)
    assert not detect_pose.jitter(v)


def test_jitter_reads_white_noise_at_its_rms():
    """On a slow real-like reach (0.5 Hz, 10 cm), white noise reads at its own 3-D RMS: the
    measure is the noise's level, not a fit's residual, so the bound means what it says."""
    rng = np.random.default_rng(2)
    n, fps = 3000, 30.0
    T = np.tile(np.eye(4), (n, 1, 1))
    t = np.arange(n) / fps
    T[:, :3, 3] = np.outer(0.1 * np.sin(2 * np.pi * 0.5 * t), [1.0, 0.5, 0.0]) + [2.0, -1.0, 1.0]
    T[:, :3, 3] += rng.normal(0, 2e-3 / np.sqrt(3), (n, 3))
    j = Q.jitter_per_frame(T, np.ones(n, bool), fps)
    assert np.nanmedian(j) == pytest.approx(Q.JITTER_MAX_MM, rel=0.05)

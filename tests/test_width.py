"""umi_ingest.width.measure: finger-tag widths on simulated sessions and real ArUco photos; bridging,
calibration, encoder logs.

The simulator is a test bed: its ground truth checks the geometry end to end, the real photos
(``../shared/fixtures/aruco_photos``) check the detector on real optics and print.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from umi_ingest.camera.video import H264Passthrough
from umi_ingest.width.measure import (
    MIN_DETECTION_RATE,
    SOURCE_ENCODER,
    SOURCE_FINGER_TAGS,
    TagWidthMeter,
    widths_from_distances,
    widths_from_encoder,
)
from umi_ingest.width.pattern import MarkerPattern, all_match
from umi_sim.session import SimConfig, simulate

PHOTOS = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "aruco_photos"
MM = 1e-3
# Under pytest-xdist, the modules sharing simulated() sessions run in one process.
pytestmark = pytest.mark.xdist_group("sim-sessions")


def simulated(tmp_path_factory, name: str, config: SimConfig) -> Path:
    """One simulated session per pytest run (per test process: ``xdist_group`` above keeps its
    users on one), shared by every test module that names it."""
    root = tmp_path_factory.getbasetemp() / "sim-sessions" / name
    if not (root / "session.json").exists():
        simulate(root, config)
    return root


class Session(SimpleNamespace):
    """A simulated session read back: right camera, its gripper and the ground truth."""


def load(root: Path, **meter_options) -> Session:
    doc = json.loads((root / "session.json").read_text())
    cam = next(c for c in doc["cameras"] if c["side"] == "right")
    grip = next(g for g in doc["grippers"] if g["side"] == "right")
    truth = np.load(root / "ground_truth" / "right_camera.npz")
    faults = json.loads((root / "ground_truth" / "truth.json").read_text())["faults"]
    with H264Passthrough(root / cam["video_file"], decode="gray") as video:
        frames = [image for _, image in video.decoded()]
    return Session(
        root=root,
        cam=cam,
        grip=grip,
        frames=frames,
        t_ns=truth["t_exposure_host_ns"],
        width_m=truth["width_m"],
        visible=truth["tags_visible"],
        faults=faults,
    )


def meter(s: Session, **options) -> TagWidthMeter:
    g = s.grip
    return TagWidthMeter(
        s.cam["intrinsics"], g["tag_ids"], g["tag_size_m"], g["width_calibration"], **options
    )


def measure_all(m: TagWidthMeter, frames) -> tuple[np.ndarray, float]:
    """Tag distances of every frame and the median time per frame (ms)."""
    distances, times = [], []
    for image in frames:
        t = time.perf_counter()
        distances.append(m.measure(image)[0])
        times.append(time.perf_counter() - t)
    return np.array(distances), 1e3 * float(np.median(times))


@pytest.fixture(scope="module")
def occluded(tmp_path_factory) -> Session:
    # 21 s: long enough for a grasp (widths 0.045..0.08 m) and the 2 s tag occlusion at 78 %.
    root = simulated(
        tmp_path_factory,
        "seed0-0.35min-occlusion",
        SimConfig(seed=0, minutes=0.35, faults=("tag_occlusion",)),
    )
    return load(root)


@pytest.fixture(scope="module")
def occluded_distances(occluded) -> np.ndarray:
    distances, ms = measure_all(meter(occluded), occluded.frames)
    print(f"\n480x360: {ms:.2f} ms/frame")
    return distances


def test_widths_within_1mm_of_ground_truth(occluded, occluded_distances):
    s = occluded
    r = widths_from_distances(s.t_ns, occluded_distances, s.grip["width_calibration"], (0, 0.088))
    assert r.source == SOURCE_FINGER_TAGS and r.calibration.origin == "session"
    err = np.abs(r.width_m - s.width_m)[s.visible]
    within = np.nan_to_num(err, nan=np.inf) < 1 * MM
    print(
        f"\nwidth error on visible frames: median {np.nanmedian(err) / MM:.3f} mm, "
        f"p95 {np.nanpercentile(err, 95) / MM:.3f} mm, max {np.nanmax(err) / MM:.3f} mm, "
        f"{100 * within.mean():.1f} % within 1 mm"
    )
    assert within.mean() >= 0.95
    # The ground truth moves: the check covers a closing and an opening, not one width.
    assert np.ptp(s.width_m[s.visible][within]) > 0.03


def test_tracking_crops_measure_as_the_roi_search_does(occluded):
    """Tracking crops find the tags near where they were: same distances, lost and found again
    around the occlusion, as a search of the whole ROI on every frame."""
    untracked, _ = measure_all(meter(occluded, track=False), occluded.frames)
    cropped, _ = measure_all(meter(occluded, follow=False), occluded.frames)
    assert np.array_equal(np.isnan(untracked), np.isnan(cropped))
    assert np.nanmax(np.abs(untracked - cropped)) < 0.1 * MM


def test_following_without_the_detector_is_as_accurate_and_recovers(occluded, occluded_distances):
    """Following (the default) skips the detector on most frames, measures as accurately as a
    search of the ROI on every frame, and hands over to the detector around the occlusion."""
    s = occluded
    m = meter(s)
    followed, _ = measure_all(m, s.frames)
    assert np.array_equal(followed, occluded_distances, equal_nan=True)  # deterministic
    assert m.frames_followed > 0.8 * len(s.frames)
    untracked, _ = measure_all(meter(s, track=False), s.frames)
    assert np.array_equal(np.isnan(untracked), np.isnan(followed))
    cal, rng = s.grip["width_calibration"], (0, 0.088)

    def rms_mm(d):
        err = (widths_from_distances(s.t_ns, d, cal, rng).width_m - s.width_m)[s.visible]
        return float(np.sqrt(np.nanmean(err**2))) / MM

    assert rms_mm(followed) <= 1.1 * rms_mm(untracked)
    # Two estimators with ~0.06 mm of error each: they agree within a few times that.
    assert np.nanmax(np.abs(untracked - followed)) < 0.25 * MM


def test_occlusion_beyond_bridge_is_invalid_and_lowers_detection_rate(occluded, occluded_distances):
    s = occluded
    (fault,) = [f for f in s.faults if f["name"] == "tag_occlusion"]
    a, b = fault["frames"]
    r = widths_from_distances(s.t_ns, occluded_distances, s.grip["width_calibration"], (0, 0.088))
    assert not r.valid[a:b].any(), "a 2 s occlusion must not be bridged"
    assert np.isnan(r.width_m[a:b]).all()
    assert (r.gap_ms[a:b] > 200).all()
    outside = np.ones(len(r.valid), bool)
    outside[a:b] = False
    assert r.valid[outside].mean() > 0.99
    assert (r.gap_ms[outside & r.valid] <= 200).all()
    expected_rate = 1 - (b - a) / len(r.valid)
    assert r.detection_rate == pytest.approx(expected_rate, abs=0.01)
    assert r.detection_rate < 1.0
    assert bool(r.warnings) == (r.detection_rate < MIN_DETECTION_RATE)


def test_gaps_up_to_0_2_s_are_bridged(occluded, occluded_distances):
    s = occluded
    d = occluded_distances.copy()
    closing = int(np.flatnonzero(np.diff(s.width_m) < -1e-4)[0])  # the gripper starts closing
    still = np.arange(20, 24)  # 4 frames: measurements 5 frames (167 ms) apart
    moving = np.arange(closing + 4, closing + 8)
    long = np.arange(closing + 30, closing + 37)  # 7 frames: 267 ms apart
    for frames in (still, moving, long):
        d[frames] = np.nan
    r = widths_from_distances(s.t_ns, d, s.grip["width_calibration"], (0, 0.088))
    for frames in (still, moving):
        assert r.valid[frames].all()
        assert ((r.gap_ms[frames] > 33) & (r.gap_ms[frames] <= 200)).all()
        a, b = frames[0] - 1, frames[-1] + 1  # the measurements around the gap
        line = np.interp(s.t_ns[frames], s.t_ns[[a, b]], r.width_m[[a, b]])
        assert np.allclose(r.width_m[frames], line, atol=1e-9)
    assert (np.abs(r.width_m[still] - s.width_m[still]) < 1 * MM).all()
    assert not r.valid[long].any()
    assert (r.gap_ms[~np.isnan(d)] == 0).all()


def test_detection_rate_warning_below_90_percent():
    t = np.arange(100, dtype=np.int64) * 33_333_333
    d = np.full(100, 0.06)
    d[::7] = np.nan  # 85 % measured
    r = widths_from_distances(t, d, None, (0.0, 0.088))
    assert r.detection_rate == pytest.approx(85 / 100)
    assert r.detection_rate < MIN_DETECTION_RATE
    assert any("below 90 %" in w for w in r.warnings)


def test_calibration_from_the_distances_seen():
    rng = np.random.default_rng(3)
    n = 900
    t = np.arange(n, dtype=np.int64) * 33_333_333 + 10**18
    truth = 0.044 + 0.044 * np.sin(np.linspace(0, 6 * np.pi, n))  # fully closes and opens
    d = truth + 0.0386 + rng.normal(0, 0.0002, n)
    d[rng.choice(n, 5, replace=False)] += 0.02  # misreads the percentiles must ignore
    d[rng.choice(n, 40, replace=False)] = np.nan
    r = widths_from_distances(t, d, None, (0.0, 0.088))
    assert r.calibration.origin == "observed" and not r.warnings
    ok = r.valid & (np.abs(r.width_m - truth) < 1 * MM)
    assert ok.mean() > 0.95

    # A session that never closes the gripper cannot calibrate itself: it says so.
    r = widths_from_distances(t, 0.0386 + 0.06 + 0.01 * np.sin(t / 1e9), None, (0.0, 0.088))
    assert any("never" in w for w in r.warnings)

    r = widths_from_distances(t[:5], np.full(5, 0.05), None, (0.0, 0.088))
    assert not r.valid.any() and r.warnings


def test_widths_from_encoder():
    t0 = 10**18
    ts = t0 + np.arange(0, 3_000_000_000, 10_000_000, dtype=np.int64)  # 100 Hz for 3 s
    truth = lambda t: 0.04 + 0.03 * np.sin((t - t0) / 1e9)  # noqa: E731
    keep = (ts < t0 + 1_000_000_000) | (ts > t0 + 1_500_000_000)  # a 0.5 s dropout
    ts, ws = ts[keep], truth(ts[keep])
    ts = np.concatenate([ts, ts[10:12]])  # duplicated rows
    ws = np.concatenate([ws, ws[10:12]])
    order = np.random.default_rng(0).permutation(len(ts))  # and out of order
    log = SimpleNamespace(host_time_ns=ts[order], width_m=ws[order])
    q = t0 + 5_000_000 + np.arange(80, dtype=np.int64) * 33_333_333
    r = widths_from_encoder(log, q, max_bridge_s=0.2, width_range_m=(0.0, 0.088))
    assert r.source == SOURCE_ENCODER
    gap = (q > t0 + 990_000_000) & (q < t0 + 1_510_000_000)  # between the samples around it
    assert not r.valid[gap].any()
    assert r.valid[~gap].all()
    assert np.abs(r.width_m[~gap] - truth(q[~gap])).max() < 0.01 * MM
    assert (r.gap_ms[~gap] <= 10.0 + 1e-6).all()


@pytest.fixture(scope="module")
def full_resolution(tmp_path_factory) -> Session:
    root = simulated(
        tmp_path_factory,
        "seed5-1440x1080",
        SimConfig(seed=5, minutes=0.03, resolution=(1440, 1080)),
    )
    return load(root)


def test_downscaled_detection_keeps_accuracy_at_1440x1080(full_resolution):
    s = full_resolution
    results = {}
    # follow=False: every frame goes through the detector, at the resolution under test.
    for name, options in (
        ("full resolution", dict(max_detect_width_px=None, min_tag_px=None, follow=False)),
        ("downscaled (defaults)", dict(follow=False)),
    ):
        m = meter(s, **options)
        d, ms = measure_all(m, s.frames)
        results[name + " scale"] = m.detection_scale(s.frames[0].shape[1])
        r = widths_from_distances(s.t_ns, d, s.grip["width_calibration"], (0, 0.088))
        err = np.nan_to_num(np.abs(r.width_m - s.width_m), nan=np.inf)
        results[name] = (ms, err)
        print(
            f"\n1440x1080 {name}: {ms:.2f} ms/frame, max error {err.max() / MM:.3f} mm, "
            f"{100 * (err < 1 * MM).mean():.1f} % within 1 mm"
        )
        assert (err < 1 * MM).mean() >= 0.95, name
    assert results["full resolution scale"] == 1.0
    assert results["downscaled (defaults) scale"] <= 0.25  # 154 px tags found at a quarter


def test_roi_falls_back_to_full_frame(occluded):
    s = occluded
    image = s.frames[10]
    top = (0.0, 0.0, 1.0, 0.4)  # the fingers are not up there
    assert np.isfinite(meter(s, roi=top).measure(image)[0])
    distance, ids = meter(s, roi=top, full_frame_fallback=False).measure(image)
    assert np.isnan(distance) and ids == ()
    # A calibration the distance cannot belong to: the measurement is gated out.
    wrong = {**s.grip["width_calibration"], "tag_distance_at_min_m": 0.3}
    wrong["tag_distance_at_max_m"] = 0.4
    g = s.grip
    m = TagWidthMeter(s.cam["intrinsics"], g["tag_ids"], g["tag_size_m"], wrong)
    distance, ids = m.measure(image)
    assert np.isnan(distance) and set(g["tag_ids"]) <= set(ids)


@pytest.mark.parametrize("model", ["none", "plumb_bob", "fisheye"])
def test_tag_centre_under_each_distortion_model(model):
    K = np.array([[700.0, 0, 720], [0, 700, 540], [0, 0, 1]])
    D = {"none": [], "plumb_bob": [-0.2, 0.05, 0.001, -0.001, 0.0], "fisheye": [0.1, -0.02, 0, 0]}
    intrinsics = dict(
        width=1440, height=1080, fx=700.0, fy=700.0, cx=720.0, cy=540.0,
        distortion_model=model, distortion=D[model],
    )  # fmt: skip
    m = TagWidthMeter(intrinsics, (0, 1), 0.016)
    h = 0.008
    tag = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])  # IPPE_SQUARE order
    rvec, tvec = np.array([0.3, -0.4, 0.1]), np.array([0.05, 0.04, 0.08])
    if model == "fisheye":
        px, _ = cv2.fisheye.projectPoints(tag[None], rvec, tvec, K, np.array(D[model]))
    else:
        px, _ = cv2.projectPoints(tag, rvec, tvec, K, np.array(D[model] or [0.0] * 5))
    centre = m.tag_centre(px.reshape(4, 2))
    assert np.allclose(centre, tvec, atol=1e-6)


# --- real photos ------------------------------------------------------------------------------


def _photo_case(name: str):
    expected = json.loads((PHOTOS / "expected_detections.json").read_text())[name]
    image = cv2.imread(str(PHOTOS / name), cv2.IMREAD_GRAYSCALE)
    if expected["dictionary"] == "DICT_6X6_250":
        dictionary = cv2.aruco.DICT_6X6_250
    else:
        fs = cv2.FileStorage(str(PHOTOS / "tutorial_dict.yml"), cv2.FILE_STORAGE_READ)
        dictionary = cv2.aruco.Dictionary()
        assert dictionary.readDictionary(fs.root())
    fs = cv2.FileStorage(str(PHOTOS / "tutorial_camera_params.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    D = fs.getNode("distortion_coefficients").mat().ravel()
    intrinsics = dict(
        width=image.shape[1], height=image.shape[0], fx=K[0, 0], fy=K[1, 1], cx=K[0, 2],
        cy=K[1, 2], distortion_model="plumb_bob", distortion=D.tolist(),
    )  # fmt: skip
    gold = {int(k): np.array(v, float) for k, v in expected["markers"].items()}
    return image, dictionary, intrinsics, gold


needs_photos = pytest.mark.skipif(
    not PHOTOS.is_dir(), reason=f"real ArUco photos not found at {PHOTOS} (../shared/fixtures)"
)
PHOTO_CASES = [
    ("singlemarkersoriginal.jpg", 1.0),
    ("choriginal.jpg", 1.0),
    ("chocclusion_original.jpg", 1.0),
    ("gboriginal.png", 2.0),  # README: .png here vs .jpg in OpenCV's test, ~1 px more
]


def _check_corners(found: dict, gold: dict, tolerance_px: float) -> None:
    # OpenCV's gold corners are its unrefined contour corners, which sit on the outermost dark
    # pixels, about half a pixel inside the marker's edge where refined corners land (here the
    # refined corners are 0.35-0.45 px further out on average). Marker centres do not move with
    # that convention, so they get the README's tolerance and corners half a pixel more.
    assert sorted(found) == sorted(gold)
    for i in gold:
        assert np.abs(found[i].mean(axis=0) - gold[i].mean(axis=0)).max() <= tolerance_px, i
        assert np.abs(found[i] - gold[i]).max() <= tolerance_px + 0.5, i


@needs_photos
@pytest.mark.parametrize(("name", "tolerance_px"), PHOTO_CASES)
def test_real_photos_ids_and_corners(name, tolerance_px):
    image, dictionary, intrinsics, gold = _photo_case(name)
    ids = sorted(gold)
    # Markers are all over these photos, not in a gripper's finger region: no ROI.
    m = TagWidthMeter(intrinsics, ids[:2], 0.04, dictionary=dictionary, roi=None)
    _check_corners(m.detect(image), gold, tolerance_px)


@needs_photos
@pytest.mark.parametrize(("name", "tolerance_px"), [PHOTO_CASES[0], PHOTO_CASES[3]])
def test_real_photos_downscaled_detection(name, tolerance_px):
    """The photos' markers (25-45 px) are too small to be halved; at twice the size (as a
    1280x960 camera would see them) the meter detects at half resolution, refines at full."""
    image, dictionary, intrinsics, gold = _photo_case(name)
    big = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    intrinsics = {**intrinsics, "width": 1280, "height": 960}
    for key in ("fx", "fy"):
        intrinsics[key] *= 2
    for key in ("cx", "cy"):
        intrinsics[key] = 2 * intrinsics[key] + 0.5
    largest = sorted(gold, key=lambda i: -np.ptp(gold[i][:, 0]))[:2]
    # No tracking: after a measurement a tracking meter looks near its own two tags only.
    m = TagWidthMeter(intrinsics, largest, 0.04, dictionary=dictionary, roi=None, track=False)
    assert np.isfinite(m.measure(big)[0])
    assert m.detection_scale(big.shape[1]) == 0.5, "detection must now run at half resolution"
    gold2 = {i: 2 * g + 0.5 for i, g in gold.items()}  # pixel centres under a 2x upscale
    _check_corners(m.detect(big), gold2, 2 * tolerance_px)


def _dictionary(d) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(d) if isinstance(d, int) else d


@needs_photos
@pytest.mark.parametrize(("name", "tolerance_px"), PHOTO_CASES)
def test_marker_pattern_reads_real_photos(name, tolerance_px):
    """The check that lets tracking skip the detector: every marker of the real photos reads as
    its own id at its refined corners, never as another id nor turned by a quarter."""
    image, dictionary, intrinsics, gold = _photo_case(name)
    dictionary = _dictionary(dictionary)
    ids = sorted(gold)
    found = TagWidthMeter(intrinsics, ids[:2], 0.04, dictionary=dictionary, roi=None).detect(image)
    assert sorted(found) == ids
    for i, corners in found.items():
        other = ids[0] if i != ids[0] else ids[1]
        assert MarkerPattern(dictionary, i).matches(image, corners), i
        assert not MarkerPattern(dictionary, other).matches(image, corners), (i, other)
        assert not MarkerPattern(dictionary, i).matches(image, np.roll(corners, 1, axis=0)), i
    # Several markers in one lookup: true only when every one of them reads as its own id.
    pats = [MarkerPattern(dictionary, i) for i in ids]
    corners = [found[i] for i in ids]
    assert all_match(image, pats, corners)
    for k in range(len(ids)):
        wrong = [*corners[:k], np.roll(corners[k], 1, axis=0), *corners[k + 1 :]]
        assert not all_match(image, pats, wrong), ids[k]


@needs_photos
def test_following_a_real_photo_measures_as_the_detector_does():
    """Real optics: the photo moved by (1.7, -0.8) px is followed (no detector) to the distance a
    fresh detection gives; the smaller photos' markers (4.5-6 px cells) do not converge tightly
    enough to be followed and go to the detector instead, with the detector's result."""
    for name, expect_follow in (("gboriginal.png", True), ("singlemarkersoriginal.jpg", False)):
        image, dictionary, intrinsics, gold = _photo_case(name)
        largest = sorted(gold, key=lambda i: -np.ptp(gold[i][:, 0]))[:2]
        shift = np.float32([[1, 0, 1.7], [0, 1, -0.8]])
        moved = cv2.warpAffine(
            image, shift, image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        m = TagWidthMeter(intrinsics, largest, 0.04, dictionary=dictionary, roi=None)
        m.measure(image)
        followed = m.measure(moved)[0]
        assert m.frames_followed == int(expect_follow), name
        fresh = TagWidthMeter(intrinsics, largest, 0.04, dictionary=dictionary, roi=None)
        assert followed == pytest.approx(fresh.measure(moved)[0], abs=0.1 * MM), name

"""The wrist-camera renderer: tags are detectable and measurable, the table moves like a plane.

All checks use real OpenCV (ArUco detection, PnP, optical flow) on rendered frames, at the default
480x360 resolution unless stated.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.poses import invert_T, make_T
from umi_sim.render import (
    FingerGeometry,
    Intrinsics,
    default_intrinsics,
    finger_mask,
    render_frame,
    table_mask,
)
from umi_sim.scene import Scene

OBJECTS = ["red cup", "yellow sponge", "blue box", "green cloth"]
GEOM = FingerGeometry()
TAG_IDS = (0, 1)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.generate(11, OBJECTS)


def look_at(eye, target, roll_rad: float = 0.0) -> np.ndarray:
    """T_world_camera of an OpenCV camera at ``eye`` with its optical axis through ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: any x in the table plane
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return make_T(R @ Rotation.from_rotvec([0, 0, roll_rad]).as_matrix(), eye)


def random_table_pose(rng: np.random.Generator) -> np.ndarray:
    """A camera 0.15-0.5 m from a point of the table, 35-85 deg above it, with some roll."""
    target = np.array([rng.uniform(-0.35, 0.35), rng.uniform(-0.25, 0.25), 0.0])
    elev, azim = np.deg2rad(rng.uniform(35, 85)), rng.uniform(-np.pi, np.pi)
    d = rng.uniform(0.15, 0.5)
    eye = target + d * np.array(
        [np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)]
    )
    return look_at(eye, target, rng.uniform(-0.4, 0.4))


def detector() -> cv2.aruco.ArucoDetector:
    # UMI's own tag detection refines corners to sub-pixel; everything else at the defaults.
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)


def detect(det: cv2.aruco.ArucoDetector, img_rgb: np.ndarray) -> dict[int, np.ndarray]:
    corners, ids, _ = det.detectMarkers(cv2.cvtColor(img_rgb, cv2.COLOR_RGB2GRAY))
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}


def width_from_tag_corners(
    corners_px: np.ndarray, intrinsics: Intrinsics, geometry: FingerGeometry
) -> float:
    """Gripper width from (2, 4, 2) ArUco corners (left tag first), by back-projection.

    The tag centre is where the quad's diagonals cross (a projective invariant), and it can only be
    on the rail line ``(s, drop, depth)`` of the camera frame; the closest point of that line to the
    back-projected ray gives ``s``. Width = ``s_right - s_left - 2 * offset``.
    """
    K_inv = np.linalg.inv(intrinsics.K)
    s = []
    for quad in corners_px:
        p = np.hstack([quad, np.ones((4, 1))])
        centre = np.cross(np.cross(p[0], p[2]), np.cross(p[1], p[3]))
        ray = K_inv @ (centre / centre[2])
        origin = np.array([0.0, geometry.drop_m, geometry.depth_m])
        A = np.column_stack([[1.0, 0.0, 0.0], -ray])
        s.append(np.linalg.lstsq(A, -origin, rcond=None)[0][0])
    return float(s[1] - s[0] - 2 * geometry.offset_m)


def width_by_pnp(corners_px: np.ndarray, intrinsics: Intrinsics, geometry: FingerGeometry) -> float:
    """Width from per-tag solvePnP with the 16 mm tag: centre distance minus both offsets."""
    h = 0.5 * geometry.tag_size_m
    obj = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64)
    centres = []
    for quad in corners_px:
        ok, _, t = cv2.solvePnP(
            obj, quad.astype(np.float64), intrinsics.K, None, flags=cv2.SOLVEPNP_IPPE
        )
        assert ok
        centres.append(t.ravel())
    return float(np.linalg.norm(centres[1] - centres[0]) - 2 * geometry.offset_m)


# --- geometry ------------------------------------------------------------------------------------


def test_intrinsics_default_fov():
    intr = default_intrinsics(480, 360)
    hfov = 2 * np.degrees(np.arctan((intr.width / 2) / intr.fx))
    assert hfov == pytest.approx(90.0, abs=0.5)
    assert intr.K.shape == (3, 3) and intr.K[0, 2] == pytest.approx(239.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        intr.fx = 1.0  # type: ignore[misc]


def test_tag_layout():
    for width in (0.0, 0.03, 0.088):
        centres = GEOM.tag_centres_camera(width)
        corners = GEOM.tag_corners_camera(width)
        assert centres.shape == (2, 3) and corners.shape == (2, 4, 3)
        assert centres[0, 0] < 0 < centres[1, 0]  # lower id on the left of the image
        assert centres[1, 0] - centres[0, 0] == pytest.approx(width + 2 * GEOM.offset_m)
        assert np.all(centres[:, 1] > 0)  # below the optical axis
        assert np.allclose(centres[:, 2], 0.075, atol=0.01)
        np.testing.assert_allclose(corners.mean(axis=1), centres, atol=1e-12)
        edges = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2)
        np.testing.assert_allclose(edges, GEOM.tag_size_m, atol=1e-12)
        # ArUco order as seen in the image: TL, TR, BR, BL.
        px = default_intrinsics().K @ corners.reshape(-1, 3).T
        uv = (px[:2] / px[2]).T.reshape(2, 4, 2)
        for q in uv:
            assert q[0, 0] < q[1, 0] and q[3, 0] < q[2, 0]  # left corners left of right ones
            assert q[0, 1] < q[3, 1] and q[1, 1] < q[2, 1]  # top corners above bottom ones
        # Tilted: not fronto-parallel, but facing the camera within 30 degrees.
        normals = -GEOM.R_camera_tag()[:, :, 2]
        to_cam = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.sum(normals * to_cam, axis=1)))
        assert np.all((angle > 8) & (angle < 30))


@pytest.mark.parametrize("size", [(480, 360), (1440, 1080)])
def test_stickers_inside_image_over_width_range(size):
    intr = default_intrinsics(*size)
    half = 0.5 * GEOM.tag_size_m + GEOM.quiet_zone_m
    for width in np.linspace(0.0, 0.088, 23):
        p = GEOM.tag_corners_camera(width, half) @ intr.K.T
        uv = p[..., :2] / p[..., 2:]
        margin = 0.015 * intr.width
        assert uv[..., 0].min() > margin and uv[..., 0].max() < intr.width - 1 - margin
        assert uv[..., 1].min() > margin and uv[..., 1].max() < intr.height - 1 - margin


# --- tags ----------------------------------------------------------------------------------------


def test_tags_detected_and_width_recovered(scene):
    intr = default_intrinsics()
    det = detector()
    rng = np.random.default_rng(2024)
    n, found, errors, pnp_errors = 200, 0, [], []
    for _ in range(n):
        T = random_table_pose(rng)
        width = float(rng.uniform(0.0, 0.088))
        img = render_frame(scene, intr, T, width, TAG_IDS, rng=rng)
        tags = detect(det, img)
        if 0 in tags and 1 in tags:
            found += 1
            corners = np.stack([tags[0], tags[1]])
            errors.append(width_from_tag_corners(corners, intr, GEOM) - width)
            pnp_errors.append(width_by_pnp(corners, intr, GEOM) - width)
    rate = found / n
    err_mm = np.abs(errors) * 1e3
    pnp_mm = np.abs(pnp_errors) * 1e3
    print(
        f"\ndetection {rate:.3f}; width error by back-projection max {err_mm.max():.3f} mm "
        f"(mean {err_mm.mean():.3f}); by PnP max {pnp_mm.max():.3f} mm (mean {pnp_mm.mean():.3f})"
    )
    assert rate >= 0.95
    assert err_mm.max() < 1.0
    assert pnp_mm.max() < 1.0


def test_tags_detected_at_full_resolution(scene):
    intr = default_intrinsics(1440, 1080)
    det = detector()
    rng = np.random.default_rng(7)
    for width in (0.0, 0.088):
        T = random_table_pose(rng)
        tags = detect(det, render_frame(scene, intr, T, width, TAG_IDS, rng=rng))
        assert {0, 1} <= tags.keys()
        corners = np.stack([tags[0], tags[1]])
        assert abs(width_from_tag_corners(corners, intr, GEOM) - width) < 0.5e-3


def test_left_gripper_ids_and_occluded_tag(scene):
    intr = default_intrinsics()
    det = detector()
    rng = np.random.default_rng(3)
    T = look_at([0.0, -0.3, 0.3], [0.0, 0.0, 0.0])
    assert {6, 7} <= detect(det, render_frame(scene, intr, T, 0.04, (6, 7), rng=rng)).keys()
    tags = detect(det, render_frame(scene, intr, T, 0.04, (6, None), rng=rng))
    assert 6 in tags and 7 not in tags


# --- scene ---------------------------------------------------------------------------------------


def test_determinism():
    a = Scene.generate(5, ["red cup", "box"])
    b = Scene.generate(5, ["red cup", "box"])
    c = Scene.generate(6, ["red cup", "box"])
    assert a.texture.tobytes() == b.texture.tobytes()
    assert a.texture.tobytes() != c.texture.tobytes()
    intr = default_intrinsics()
    T = look_at([0.1, -0.3, 0.25], [0.0, 0.05, 0.0], 0.2)
    img1 = render_frame(a, intr, T, 0.05, TAG_IDS, rng=np.random.default_rng(1), blur_px=3.0)
    img2 = render_frame(b, intr, T, 0.05, TAG_IDS, rng=np.random.default_rng(1), blur_px=3.0)
    assert img1.dtype == np.uint8 and img1.shape == (360, 480, 3)
    assert img1.tobytes() == img2.tobytes()


def test_objects_placed_and_coloured(scene):
    assert list(scene.object_positions) == OBJECTS
    texel = scene.texel_m
    for obj in scene.objects:
        p = scene.object_positions[obj.name]
        assert p.shape == (3,) and p[2] == 0.0
        assert abs(p[0]) < 0.6 - obj.radius_m and abs(p[1]) < 0.4 - obj.radius_m
        col = round((p[0] + 0.6) / texel - 0.5)
        row = round((0.4 - p[1]) / texel - 0.5)
        rgb = scene.texture[row - 3 : row + 4, col - 3 : col + 4].reshape(-1, 3).mean(axis=0)
        dominant = {"red": 0, "green": 1, "blue": 2}
        for word, channel in dominant.items():
            if word in obj.name:
                assert np.argmax(rgb) == channel, (obj.name, rgb)
        if "yellow" in obj.name:
            assert min(rgb[0], rgb[1]) > rgb[2]
    assert {o.shape for o in scene.objects} == {"disc", "rect"}
    dup = Scene.generate(1, ["cup", "cup"], texel_m=0.002)
    assert list(dup.object_positions) == ["cup", "cup#2"]
    assert np.linalg.norm(dup.object_positions["cup"] - dup.object_positions["cup#2"]) > 0.08


# --- table and horizon ---------------------------------------------------------------------------


def _without_table(scene: Scene) -> Scene:
    return dataclasses.replace(
        scene, texture_levels=[np.zeros_like(t) for t in scene.texture_levels]
    )


def _plain(scene, intr, T):
    return render_frame(scene, intr, T, 0.05, (None, None), noise_std=0.0, rng=None)


def test_looking_up_sees_only_background(scene):
    intr = default_intrinsics()
    T = look_at([0.0, 0.0, 0.3], [0.2, 0.3, 1.0])
    assert not table_mask(scene, intr, T).any()
    img = _plain(scene, intr, T)
    assert img.tobytes() == _plain(_without_table(scene), intr, T).tobytes()
    assert img.std() > 5  # the room has structure


def test_looking_down_sees_only_table(scene):
    intr = default_intrinsics()
    T = look_at([0.0, 0.0, 0.3], [0.0, 0.0, 0.0])
    assert table_mask(scene, intr, T).all()
    outside = ~cv2.dilate(finger_mask(intr, 0.05).astype(np.uint8), np.ones((5, 5))).astype(bool)
    black = _plain(_without_table(scene), intr, T)
    assert black[outside].max() == 0  # every pixel but the fingers is table
    # And it is the right part of the texture: an independent warp of the texture matches.
    img = _plain(scene, intr, T)
    Tcw = invert_T(T)
    H = intr.K @ np.column_stack([Tcw[:3, 0], Tcw[:3, 1], Tcw[:3, 3]]) @ scene.H_world_texel(0)
    expected = cv2.warpPerspective(scene.texture, H, (intr.width, intr.height))
    a = cv2.GaussianBlur(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), (0, 0), 1.5)[outside].astype(float)
    b = cv2.GaussianBlur(cv2.cvtColor(expected, cv2.COLOR_RGB2GRAY), (0, 0), 1.5)[outside]
    assert np.corrcoef(a, b.astype(float))[0, 1] > 0.95


def test_horizon_is_a_half_plane_and_table_edge_exact(scene):
    intr = default_intrinsics()
    T = look_at([0.1, -0.35, 0.18], [0.0, 0.4, 0.08], roll_rad=0.25)
    uu, vv = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu, float)])
    d = np.einsum("ij,jhw->ihw", T[:3, :3], rays)
    below = d[2] < 0
    t = np.where(below, -T[2, 3] / np.where(below, d[2], -1.0), 0.0)
    hit = T[:3, 3, None, None] + t * d
    expected = below & (np.abs(hit[0]) < 0.6) & (np.abs(hit[1]) < 0.4)
    assert expected.any() and (~below).any()  # the horizon and the table edge are both in view
    got = table_mask(scene, intr, T)
    # Compare away from the boundaries (pixel-centre rounding of polygon edges).
    k = np.ones((3, 3), np.uint8)
    e8 = expected.astype(np.uint8)
    interior = cv2.erode(e8, k).astype(bool) | ~cv2.dilate(e8, k).astype(bool)
    assert np.array_equal(got[interior], expected[interior])
    assert not (got & ~below).any()  # nothing above the horizon
    # The image shows the background exactly where the table is not.
    img = _plain(scene, intr, T)
    black = _plain(_without_table(scene), intr, T)
    fingers = cv2.dilate(finger_mask(intr, 0.05).astype(np.uint8), np.ones((5, 5))).astype(bool)
    away = interior & ~expected & ~fingers
    assert np.array_equal(img[away], black[away])
    on_table = interior & expected & ~fingers
    assert (black[on_table] == 0).all() and img[on_table].mean() > 40


# --- motion --------------------------------------------------------------------------------------


def _track(img1, img2, mask):
    g1 = cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(img2, cv2.COLOR_RGB2GRAY)
    p1 = cv2.goodFeaturesToTrack(g1, 400, 0.01, 7, mask=mask.astype(np.uint8) * 255)
    p2, status, _ = cv2.calcOpticalFlowPyrLK(g1, g2, p1, None, winSize=(21, 21), maxLevel=3)
    ok = status.ravel() == 1
    return p1.reshape(-1, 2)[ok], p2.reshape(-1, 2)[ok]


def _apply_H(H, pts):
    p = np.hstack([pts, np.ones((len(pts), 1))]) @ H.T
    return p[:, :2] / p[:, 2:]


def test_optical_flow_matches_camera_rotation(scene):
    intr = default_intrinsics()
    rng = np.random.default_rng(9)
    T1 = look_at([0.05, -0.3, 0.25], [0.0, 0.05, 0.0], 0.1)
    dR = Rotation.from_rotvec(np.deg2rad([1.2, -1.5, 0.8])).as_matrix()
    T2 = T1 @ make_T(dR, np.zeros(3))  # rotate about the camera centre
    img1 = render_frame(scene, intr, T1, 0.05, TAG_IDS, rng=rng)
    img2 = render_frame(scene, intr, T2, 0.05, TAG_IDS, rng=rng)
    fingers = cv2.dilate(finger_mask(intr, 0.05).astype(np.uint8), np.ones((15, 15)))
    p1, p2 = _track(img1, img2, ~fingers.astype(bool))
    assert len(p1) > 150
    # x2 ~ K R_c2c1 K^-1 x1, with R_c2c1 = dR^T.
    H = intr.K @ dR.T @ np.linalg.inv(intr.K)
    err = np.linalg.norm(p2 - _apply_H(H, p1), axis=1)
    flow = np.linalg.norm(p2 - p1, axis=1)
    print(f"\nrotation flow {np.median(flow):.1f} px, median error {np.median(err):.3f} px")
    assert np.median(flow) > 5
    assert np.median(err) < 1.0


def test_optical_flow_matches_plane_homography_under_translation(scene):
    intr = default_intrinsics()
    rng = np.random.default_rng(10)
    T1 = look_at([-0.1, -0.25, 0.3], [0.0, 0.05, 0.0], -0.2)
    T2 = T1 @ make_T(np.eye(3), [0.01, -0.006, 0.012])
    img1 = render_frame(scene, intr, T1, 0.03, TAG_IDS, rng=rng)
    img2 = render_frame(scene, intr, T2, 0.03, TAG_IDS, rng=rng)
    fingers = cv2.dilate(finger_mask(intr, 0.03).astype(np.uint8), np.ones((15, 15))).astype(bool)
    table = cv2.erode(table_mask(scene, intr, T1).astype(np.uint8), np.ones((15, 15))).astype(bool)
    p1, p2 = _track(img1, img2, table & ~fingers)
    assert len(p1) > 150

    def H_image_world(T):
        Tcw = invert_T(T)
        return intr.K @ np.column_stack([Tcw[:3, 0], Tcw[:3, 1], Tcw[:3, 3]])

    H = H_image_world(T2) @ np.linalg.inv(H_image_world(T1))
    err = np.linalg.norm(p2 - _apply_H(H, p1), axis=1)
    assert np.median(err) < 1.0


# --- sensor --------------------------------------------------------------------------------------


def test_gain_blur_and_noise(scene):
    intr = default_intrinsics()
    T = look_at([0.0, -0.3, 0.3], [0.0, 0.0, 0.0])

    def frame(seed=0, **kw):
        return render_frame(scene, intr, T, 0.05, TAG_IDS, rng=np.random.default_rng(seed), **kw)

    base = frame(noise_std=0.0).astype(float)
    assert frame(1, noise_std=0.0).tobytes() == frame(2, noise_std=0.0).tobytes()
    diff = frame(1).astype(float) - frame(2).astype(float)
    assert 2.0 < diff.std() < 3.6  # two draws of std-2 noise: about 2 * sqrt(2)
    over = frame(noise_std=0.0, gain=2.5)
    assert over.mean() > 1.6 * base.mean() and (over == 255).mean() > 0.2
    under = frame(noise_std=0.0, gain=0.3)
    assert under.mean() < 0.35 * base.mean()

    def sharpness(img):
        return cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()

    blurred = frame(noise_std=0.0, blur_px=12.0, blur_angle_rad=0.6)
    assert sharpness(blurred) < 0.3 * sharpness(base.astype(np.uint8))
    assert abs(blurred.astype(float).mean() - base.mean()) < 2.0  # blur keeps the exposure
    smeared = frame(noise_std=0.0, blur_px=25.0, blur_angle_rad=0.6)
    assert not detect(detector(), smeared)  # badly blurred tags are lost


@pytest.mark.parametrize("length, angle", [(12.0, 0.6), (12.0, 0.0), (5.0, np.pi / 2), (7.5, 2.5)])
def test_motion_blur_is_centred_and_keeps_energy(length, angle):
    from umi_sim.render import _motion_blur

    dot = np.zeros((61, 61, 3), np.uint8)
    dot[30, 30] = 200
    out = _motion_blur(dot, length, angle)[..., 0].astype(float)
    ys, xs = np.mgrid[:61, :61]
    assert (out * xs).sum() / out.sum() == pytest.approx(30.0, abs=0.05)
    assert (out * ys).sum() / out.sum() == pytest.approx(30.0, abs=0.05)
    assert out.sum() == pytest.approx(200.0, rel=0.03)
    # The smear runs along the blur direction and spans about ``length`` pixels.
    d = np.array([np.cos(angle), np.sin(angle)])
    along = (xs - 30) * d[0] + (ys - 30) * d[1]
    spread = np.sqrt((out * along**2).sum() / out.sum())
    assert spread == pytest.approx(length / np.sqrt(12), rel=0.15)  # a box of width L

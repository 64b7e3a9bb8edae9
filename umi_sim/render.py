"""Wrist-camera images of the simulated scene: the table by one homography, fingers and tags on top.

Frames and units (metres, radians; poses ``T_parent_child`` as in :mod:`schemas.poses`):

- ``world``: the scene frame of :mod:`umi_sim.scene` (``table`` in :mod:`umi_sim.rig`): z up, the
  table top is the plane z = 0, centred at the origin.
- ``camera``: the wrist camera's optical frame, OpenCV convention (x right, y down, z forward).
  Pixel coordinates are OpenCV's too: pixel ``(u, v)`` has its centre at integer ``(u, v)``.
- ``tag``: one finger tag, origin at the tag centre, x along the tag's top edge (image right),
  y down the tag, z into the tag (away from the camera). Its corners in ArUco order (top-left,
  top-right, bottom-right, bottom-left, as seen in the image) are
  ``(-h, -h), (h, -h), (h, h), (-h, h)``.

The camera is mounted on the gripper, so fingers and tags are rigid in the camera frame and only the
gripper width moves them, along the camera's x axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from schemas.intrinsics import Intrinsics
from umi_sim.scene import Scene

__all__ = [
    "Scene",
    "Intrinsics",
    "default_intrinsics",
    "lens_intrinsics",
    "FingerGeometry",
    "render_frame",
    "table_mask",
    "finger_mask",
]

_SHIFT = 4  # fractional bits for cv2 polygon drawing, so edges sit at sub-pixel positions
_ONE = 1 << _SHIFT


def default_intrinsics(width: int = 480, height: int = 360, hfov_deg: float = 90.0) -> Intrinsics:
    """Square-pixel pinhole with ``hfov_deg`` horizontal field of view, principal point centred.

    Real UMI cameras use wider fisheye lenses; a 90 degree pinhole keeps the geometry exact while
    still seeing the fingers and the table ahead.
    """
    f = 0.5 * width / np.tan(0.5 * np.deg2rad(hfov_deg))
    return Intrinsics(width, height, f, f, 0.5 * (width - 1), 0.5 * (height - 1))


@dataclass(frozen=True)
class FingerGeometry:
    """Where the finger tags sit in the camera frame (metres, degrees).

    Tag centres are at ``(-+(width / 2 + offset_m), drop_m, depth_m)``: the lower tag id on the left
    finger (-x), the higher on the right. Each tag is tilted by ``pitch_deg`` about the camera's x
    axis (its lower edge nearer the camera) and by ``yaw_deg`` about its own vertical (its outer
    edge nearer), both towards the lens: the tag normal is then 13-25 degrees off the line of sight,
    facing the camera mostly but not exactly. The defaults keep both stickers (quiet zone
    included) at least 2 % of the image width inside a 4:3 image with a 90 degree horizontal field
    of view, over widths 0 to 0.088 m.
    """

    tag_size_m: float = 0.016  # black marker border, what ArUco reports corners of
    quiet_zone_m: float = 0.0025  # white margin printed around the marker
    offset_m: float = 0.012  # from the finger's inner face to its tag centre, along x
    depth_m: float = 0.075
    drop_m: float = 0.032
    pitch_deg: float = 10.0
    yaw_deg: float = 12.0
    body_margin_m: float = 0.003  # finger body beyond the sticker on the sides and top
    body_length_m: float = 0.05  # finger body below the tag centre, along the tag's y
    body_rgb: tuple[int, int, int] = (96, 98, 104)
    marker_black: int = 28  # printed ink and paper, not ideal 0 and 255
    marker_white: int = 232

    def R_camera_tag(self) -> np.ndarray:
        """(2, 3, 3) tag orientations in the camera frame: left (lower id) tag first."""
        p = -np.deg2rad(self.pitch_deg)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
        out = []
        for sign in (-1.0, 1.0):
            y = sign * np.deg2rad(self.yaw_deg)
            ry = np.array(
                [[np.cos(y), 0.0, np.sin(y)], [0.0, 1.0, 0.0], [-np.sin(y), 0.0, np.cos(y)]]
            )
            out.append(rx @ ry)
        return np.stack(out)

    def tag_centres_camera(self, width_m: float) -> np.ndarray:
        """(2, 3) tag centres in the camera frame for gripper width ``width_m`` (left tag first)."""
        half = 0.5 * width_m + self.offset_m
        return np.array([[-half, self.drop_m, self.depth_m], [half, self.drop_m, self.depth_m]])

    def tag_corners_camera(self, width_m: float, half_size_m: float | None = None) -> np.ndarray:
        """(2, 4, 3) tag corners in the camera frame, ArUco order (TL, TR, BR, BL in the image).

        ``half_size_m`` defaults to half the marker size; pass a larger one for the sticker or body.
        """
        h = 0.5 * self.tag_size_m if half_size_m is None else half_size_m
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        R = self.R_camera_tag()
        return self.tag_centres_camera(width_m)[:, None, :] + np.einsum("tij,cj->tci", R, local)

    def body_corners_camera(self, width_m: float, quiet_zone_m: float | None = None) -> np.ndarray:
        """(2, 4, 3) finger body outlines in the tag planes: around the sticker, down the finger."""
        q = self.quiet_zone_m if quiet_zone_m is None else quiet_zone_m
        a = 0.5 * self.tag_size_m + q + self.body_margin_m
        b = self.body_length_m
        local = np.array([[-a, -a, 0.0], [a, -a, 0.0], [a, b, 0.0], [-a, b, 0.0]])
        # A small step back (+z in the tag frame) so the body is never in front of its tag.
        local[:, 2] = 1e-4
        R = self.R_camera_tag()
        return self.tag_centres_camera(width_m)[:, None, :] + np.einsum("tij,cj->tci", R, local)


def _project(K: np.ndarray, p_camera: np.ndarray) -> np.ndarray:
    uvw = p_camera @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


# --- table -------------------------------------------------------------------------------------


def _clip_polygon(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of ``poly`` (N, D) where ``poly @ normal >= offset``."""
    if len(poly) == 0:
        return poly
    d = poly @ normal - offset
    if d.min() >= 0:
        return poly
    out = []
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            out.append(poly[i] + (poly[j] - poly[i]) * (d[i] / (d[i] - d[j])))
    return np.array(out).reshape(-1, poly.shape[1])


def _table_polygon_px(scene: Scene, K: np.ndarray, T_camera_world: np.ndarray, w: int, h: int):
    """Image polygon (N, 2) of the visible table, clipped to a guard band around the image.

    Clipping in 3D at the camera's near plane is what turns "the ray hits the plane in front of the
    camera" into a polygon: with the camera above the table, the clipped edge is the horizon line.
    """
    if -(T_camera_world[:3, 2] @ T_camera_world[:3, 3]) <= 0.0:  # camera height in the world
        return np.zeros((0, 2))  # the camera is at or under the table top: only its underside
    corners = scene.table_corners_world() @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    poly = _clip_polygon(corners, np.array([0.0, 0.0, 1.0]), 1e-4)
    if len(poly) == 0:
        return np.zeros((0, 2))
    poly = _project(K, poly)
    # A guard band of one image size keeps cv2's fixed-point polygon fill far from overflow.
    for n, o in (((1, 0), -w), ((-1, 0), -2 * w), ((0, 1), -h), ((0, -1), -2 * h)):
        poly = _clip_polygon(poly, np.array(n, float), o)
    return poly


def _covers_image(poly: np.ndarray, w: int, h: int) -> bool:
    """True when the convex ``poly`` contains the whole image rectangle."""
    if len(poly) < 3:
        return False
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    e = np.roll(poly, -1, axis=0) - poly
    rel = corners[:, None, :] - poly[None, :, :]
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    return bool(np.all(cross >= 0) or np.all(cross <= 0))


def _H_image_world(K: np.ndarray, T_camera_world: np.ndarray) -> np.ndarray:
    """Homography from table-plane ``(x, y, 1)`` to pixels: ``K [r1 r2 t]``."""
    R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def _mip_level(H_img_tex0: np.ndarray, poly: np.ndarray, w: int, h: int, n_levels: int) -> int:
    """Mip level whose texels are about one pixel at the centre of the visible table."""
    inside = poly
    for n, o in (((1, 0), 0), ((-1, 0), -(w - 1)), ((0, 1), 0), ((0, -1), -(h - 1))):
        inside = _clip_polygon(inside, np.array(n, float), o)
    if len(inside) == 0:
        return 0
    u, v = inside.mean(axis=0)
    M = np.linalg.inv(H_img_tex0)
    q = M @ np.array([u, v, 1.0])
    J = (M[:2, :2] * q[2] - np.outer(q[:2], M[2, :2])) / q[2] ** 2
    texels_per_px = np.sqrt(abs(np.linalg.det(J)))
    return int(np.clip(np.floor(np.log2(max(texels_per_px, 1e-9)) + 0.25), 0, n_levels - 1))


def table_mask(scene: Scene, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose ray hits the table top in front of the camera."""
    w, h = intrinsics.width, intrinsics.height
    poly = _table_polygon_px(scene, intrinsics.K, np.linalg.inv(T_world_camera), w, h)
    mask = np.zeros((h, w), np.uint8)
    if len(poly) >= 3:
        cv2.fillConvexPoly(mask, np.round(poly * _ONE).astype(np.int32), 1, cv2.LINE_8, _SHIFT)
    return mask.astype(bool)


# --- background and shading --------------------------------------------------------------------


@dataclass(frozen=True)
class _Grid:
    """A coarse pixel grid for per-ray work that is smooth in the image, upsampled afterwards."""

    rays_camera: np.ndarray  # (gh * gw, 3) float32 unit rays through the grid points
    shape: tuple[int, int]  # (gh, gw)
    vignette: np.ndarray  # (gh * gw,) lens fall-off


@lru_cache(maxsize=16)
def _grid(intrinsics: Intrinsics, columns: int) -> _Grid:
    w, h = intrinsics.width, intrinsics.height
    gw = min(w, columns)
    gh = max(2, round(h * gw / w))
    # cv2.resize (INTER_LINEAR) puts grid point j at full-res coordinate (j + 0.5) * scale - 0.5.
    u = (np.arange(gw) + 0.5) * (w / gw) - 0.5
    v = (np.arange(gh) + 0.5) * (h / gh) - 0.5
    uu, vv = np.meshgrid(u, v)
    rays = np.stack(
        [
            (uu - intrinsics.cx) / intrinsics.fx,
            (vv - intrinsics.cy) / intrinsics.fy,
            np.ones_like(uu),
        ],
        axis=-1,
    ).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    vignette = 0.6 + 0.4 * rays[:, 2] ** 2
    return _Grid(rays.astype(np.float32), (gh, gw), vignette.astype(np.float32))


def _shade(intrinsics: Intrinsics, T_world_camera: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 shading factor (255 = 1): lens vignetting times a mild distance haze.

    Light falls off away from the lit work area, which makes depth visible; both factors are so
    smooth that a 40-column grid, upsampled, is enough.
    """
    g = _grid(intrinsics, 40)
    rays_z = g.rays_camera @ T_world_camera[2, :3].astype(np.float32)
    cam_z = T_world_camera[2, 3]
    dist = np.full(len(rays_z), 3.0, np.float32)
    down = rays_z < -1e-6
    if cam_z > 0:
        dist[down] = np.minimum(cam_z / -rays_z[down], 3.0)
    shade = g.vignette * (0.65 + 0.35 * np.exp(-dist / 1.2))
    shade8 = np.clip(shade * 255.0, 0, 255).astype(np.uint8).reshape(g.shape)
    size = (intrinsics.width, intrinsics.height)
    return cv2.resize(cv2.merge([shade8] * 3), size, interpolation=cv2.INTER_LINEAR)


def _background(scene: Scene, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 room behind the table: the environment map looked up per ray, on a coarse
    grid (a distant, slightly defocused background) and upsampled."""
    g = _grid(intrinsics, 120)
    rays = g.rays_camera @ T_world_camera[:3, :3].T.astype(np.float32)
    env = scene.environment
    rows, cols = env.shape[:2]
    az = np.arctan2(rays[:, 1], rays[:, 0])
    polar = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    map_x = ((az + np.pi) * (cols / (2 * np.pi)) - 0.5).reshape(g.shape)
    map_y = (polar * (rows / np.pi) - 0.5).reshape(g.shape)
    small = cv2.remap(env, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    size = (intrinsics.width, intrinsics.height)
    return cv2.resize(small, size, interpolation=cv2.INTER_LINEAR)


# --- fingers and tags --------------------------------------------------------------------------

_ARUCO = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


@lru_cache(maxsize=64)
def _sticker(tag_id: int, cell_px: int, quiet_px: int, black: int, white: int) -> np.ndarray:
    """RGB sticker: the 6x6-cell marker (1-cell black border) inside a white quiet zone."""
    marker = cv2.aruco.generateImageMarker(_ARUCO, tag_id, 6 * cell_px, borderBits=1)
    marker = np.where(marker > 127, white, black).astype(np.uint8)
    marker = cv2.copyMakeBorder(marker, *[quiet_px] * 4, cv2.BORDER_CONSTANT, value=white)
    return cv2.merge([marker] * 3)


def _sticker_params(intrinsics: Intrinsics, geometry: FingerGeometry) -> tuple[int, int]:
    """Source resolution about 1:1 with the projected marker, so bilinear warping does not alias."""
    px = intrinsics.fx * geometry.tag_size_m / geometry.depth_m
    cell = max(2, int(round(px / 6.0)))
    quiet = max(1, int(round(geometry.quiet_zone_m / geometry.tag_size_m * 6 * cell)))
    return cell, quiet


def finger_mask(
    intrinsics: Intrinsics, width_m: float, geometry: FingerGeometry = FingerGeometry()
) -> np.ndarray:
    """(H, W) bool: pixels covered by the finger bodies (and their tags) at ``width_m``."""
    mask = np.zeros((intrinsics.height, intrinsics.width), np.uint8)
    for quad in _project(intrinsics.K, geometry.body_corners_camera(width_m)):
        cv2.fillConvexPoly(mask, np.round(quad * _ONE).astype(np.int32), 1, cv2.LINE_8, _SHIFT)
    return mask.astype(bool)


def _draw_fingers(
    frame: np.ndarray,
    intrinsics: Intrinsics,
    geometry: FingerGeometry,
    width_m: float,
    tag_ids: tuple[int | None, int | None],
) -> None:
    K, w, h = intrinsics.K, intrinsics.width, intrinsics.height
    cell, quiet = _sticker_params(intrinsics, geometry)
    # The printed quiet zone in metres that the source pixels imply, so the marker's black border
    # lands exactly on tag_corners_camera.
    quiet_m = quiet / (6 * cell) * geometry.tag_size_m
    bodies = _project(K, geometry.body_corners_camera(width_m, quiet_m))
    stickers = _project(
        K, geometry.tag_corners_camera(width_m, 0.5 * geometry.tag_size_m + quiet_m)
    )
    for body, quad, tag_id in zip(bodies, stickers, tag_ids, strict=True):
        cv2.fillConvexPoly(
            frame, np.round(body * _ONE).astype(np.int32), geometry.body_rgb, cv2.LINE_AA, _SHIFT
        )
        if tag_id is None:
            continue
        src = _sticker(int(tag_id), cell, quiet, geometry.marker_black, geometry.marker_white)
        n = src.shape[0]
        src_quad = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        x0, y0 = np.maximum(np.floor(quad.min(axis=0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(quad.max(axis=0)).astype(int) + 2, (w, h))
        if x1 <= x0 or y1 <= y0:
            continue
        H = cv2.getPerspectiveTransform(
            src_quad.astype(np.float32), (quad - [x0, y0]).astype(np.float32)
        )
        roi = frame[y0:y1, x0:x1].copy()
        cv2.warpPerspective(
            src, H, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )  # fmt: skip
        frame[y0:y1, x0:x1] = roi


# --- sensor ------------------------------------------------------------------------------------

_NOISE_PAD = 64


@lru_cache(maxsize=4)
def _noise_bank(w: int, h: int, std_centi: int) -> tuple[np.ndarray, np.ndarray]:
    """Positive and negative parts of one fixed Gaussian noise field, larger than the image.

    Drawing fresh Gaussian noise for a 1440x1080x3 frame costs more than the whole render, so each
    frame takes a random crop of this bank: per-pixel noise that still differs frame to frame.
    """
    rng = np.random.default_rng(1_000_003 * w + h * 1009 + std_centi)
    n = np.rint(rng.normal(0.0, std_centi / 100.0, (h + _NOISE_PAD, w + _NOISE_PAD, 3)))
    return np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)


def _motion_blur(frame: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """Linear motion blur: the image averaged along a ``length_px`` segment at ``angle_rad``."""
    half = 0.5 * length_px
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    r = int(np.ceil(half)) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    n = max(2, int(np.ceil(length_px * 4)))
    # Bilinear splats of many points along the segment give fractional lengths and any angle.
    for t in np.linspace(-half, half, n):
        x, y = r + t * c, r + t * s
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    rows = np.flatnonzero(k.sum(axis=1) > 1e-6)
    cols = np.flatnonzero(k.sum(axis=0) > 1e-6)
    k = k[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    k /= k.sum()
    # filter2D anchors at the kernel centre; cropping asymmetric rows/cols would shift the image.
    anchor = (r - cols[0], r - rows[0])
    return cv2.filter2D(frame, -1, k, anchor=anchor, borderType=cv2.BORDER_REPLICATE)


# --- frame -------------------------------------------------------------------------------------


def render_frame(
    scene: Scene,
    intrinsics: Intrinsics,
    T_world_camera: np.ndarray,
    width_m: float,
    tag_ids: tuple[int | None, int | None],
    *,
    gain: float = 1.0,
    blur_px: float = 0.0,
    noise_std: float = 2.0,
    rng: np.random.Generator | None,
    geometry: FingerGeometry = FingerGeometry(),
    blur_angle_rad: float = 0.0,
) -> np.ndarray:
    """One (H, W, 3) uint8 RGB wrist-camera image.

    ``T_world_camera``: camera pose in the scene frame (4x4, metres). ``width_m``: gripper width.
    ``tag_ids``: (left/lower id, right/higher id), e.g. (0, 1) or (6, 7); ``None`` leaves that
    finger without a visible tag (occlusion). ``gain`` scales exposure (saturating); ``blur_px`` is
    a linear motion blur length in pixels along ``blur_angle_rad`` (0 = image x), applied to the
    whole frame, fingers included; ``noise_std`` is Gaussian sensor noise in grey levels. ``rng`` is
    used only for noise (it may be None when ``noise_std`` is 0), so equal inputs and equal
    generator states give equal bytes.
    """
    if intrinsics.distorted:
        # A real lens: render the ideal pinhole image, wide enough for every pixel the lens sees,
        # and move each pixel to where the lens puts it; sensor noise comes after the lens.
        pinhole, map_x, map_y = _lens_maps(intrinsics)
        ideal = render_frame(
            scene,
            pinhole,
            T_world_camera,
            width_m,
            tag_ids,
            gain=gain,
            blur_px=blur_px,
            noise_std=0.0,
            rng=None,
            geometry=geometry,
            blur_angle_rad=blur_angle_rad,
        )
        frame = cv2.remap(ideal, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return _sensor_noise(frame, noise_std, rng)
    w, h = intrinsics.width, intrinsics.height
    K = intrinsics.K
    T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
    T_camera_world = np.linalg.inv(T_world_camera)
    poly = _table_polygon_px(scene, K, T_camera_world, w, h)
    full = _covers_image(poly, w, h)

    if len(poly) >= 3:
        H0 = _H_image_world(K, T_camera_world) @ scene.H_world_texel(0)
        level = _mip_level(H0, poly, w, h, len(scene.texture_levels))
        H = _H_image_world(K, T_camera_world) @ scene.H_world_texel(level)
        tex = scene.texture_levels[level]
    if full:
        frame = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR)
    else:
        frame = _background(scene, intrinsics, T_world_camera)
        if len(poly) >= 3:
            # Warp only the polygon's bounding box, then keep the pixels inside the polygon: the
            # rest of the box would show the plane's mirror image behind the camera.
            x0, y0 = np.maximum(np.floor(poly.min(axis=0)).astype(int), 0)
            x1, y1 = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 1, (w, h))
            if x1 > x0 and y1 > y0:
                shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
                part = cv2.warpPerspective(
                    tex, shift @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR
                )
                mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
                pts = np.round((poly - [x0, y0]) * _ONE).astype(np.int32)
                cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_8, _SHIFT)
                frame[y0:y1, x0:x1] = cv2.copyTo(part, mask, frame[y0:y1, x0:x1])
    frame = cv2.multiply(frame, _shade(intrinsics, T_world_camera), scale=1.0 / 255.0)

    _draw_fingers(frame, intrinsics, geometry, width_m, tag_ids)

    if blur_px > 0.05:
        frame = _motion_blur(frame, blur_px, blur_angle_rad)
    if gain != 1.0:
        frame = cv2.convertScaleAbs(frame, alpha=gain)
    return _sensor_noise(frame, noise_std, rng)


def _sensor_noise(frame: np.ndarray, noise_std: float, rng: np.random.Generator | None):
    if noise_std > 0:
        if rng is None:
            raise ValueError("noise_std > 0 needs an rng (where the noise pattern starts)")
        h, w = frame.shape[:2]
        pos, neg = _noise_bank(w, h, int(round(noise_std * 100)))
        ox, oy = rng.integers(0, _NOISE_PAD, 2)
        frame = cv2.add(frame, pos[oy : oy + h, ox : ox + w])
        frame = cv2.subtract(frame, neg[oy : oy + h, ox : ox + w])
    return frame


@lru_cache(maxsize=8)
def _lens_maps(lens: Intrinsics) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """The pinhole camera (same ``K``, padded) whose image :func:`cv2.remap` turns into what
    ``lens`` records, and the two float32 maps (distorted pixel -> pinhole pixel)."""
    v, u = np.mgrid[0 : lens.height, 0 : lens.width].astype(np.float64)
    ideal = lens.undistort_points(np.stack([u.ravel(), v.ravel()], axis=1))
    pad_x = int(np.ceil(max(0.0, -ideal[:, 0].min(), ideal[:, 0].max() - (lens.width - 1)))) + 2
    pad_y = int(np.ceil(max(0.0, -ideal[:, 1].min(), ideal[:, 1].max() - (lens.height - 1)))) + 2
    pad_x, pad_y = pad_x + pad_x % 2, pad_y + pad_y % 2
    pinhole = Intrinsics(
        lens.width + 2 * pad_x,
        lens.height + 2 * pad_y,
        lens.fx,
        lens.fy,
        lens.cx + pad_x,
        lens.cy + pad_y,
    )
    shape = (lens.height, lens.width)
    map_x = (ideal[:, 0] + pad_x).reshape(shape).astype(np.float32)
    map_y = (ideal[:, 1] + pad_y).reshape(shape).astype(np.float32)
    return pinhole, map_x, map_y


def lens_intrinsics(
    width: int, height: int, rng: np.random.Generator, hfov_deg: float = 90.0
) -> Intrinsics:
    """:func:`default_intrinsics` with a plumb-bob lens drawn from ``rng`` (``docs/sim_realism.md``):
    barrel ``k1`` -0.12 to -0.05, ``k2`` 0 to 0.03, tangential ``p1``, ``p2`` of about 1e-3."""
    pinhole = default_intrinsics(width, height, hfov_deg)
    k1, k2 = rng.uniform(-0.12, -0.05), rng.uniform(0.0, 0.03)
    p1, p2 = rng.normal(0, 1e-3, 2)
    return Intrinsics(
        width,
        height,
        pinhole.fx,
        pinhole.fy,
        pinhole.cx,
        pinhole.cy,
        distortion_model="plumb_bob",
        distortion=tuple(round(float(c), 6) for c in (k1, k2, p1, p2, 0.0)),
    )

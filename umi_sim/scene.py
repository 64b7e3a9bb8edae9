"""The simulated workspace: a textured table with flat objects on it, and a room around it.

Frame: the scene frame (called ``world`` by :mod:`umi_sim.render`; ``table`` in :mod:`umi_sim.rig`)
is z up, metres, with the table top the plane z = 0 and the table centred at the origin, its long
side along x. Everything on the table is a flat decal baked into the table texture, so the renderer
draws the whole table with one homography.

Texture layout: pixel ``(col, row)`` of ``Scene.texture`` has its centre at world
``x = (col + 0.5) * texel_m - size_x / 2``, ``y = size_y / 2 - (row + 0.5) * texel_m`` (rows run
towards -y so that the image looks like the table seen from above, +y up).

The background is an equirectangular environment map (``Scene.environment``, RGB): column = azimuth
``atan2(y, x)`` from -pi to pi, row = polar angle from straight up (row 0) to straight down.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import cast

import cv2
import numpy as np

from schemas.charuco import CharucoSpec

__all__ = ["COLOURS", "SceneObject", "Scene"]

# RGB. Saturated enough to stay distinguishable under the renderer's gain and shading.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 35, 35),
    "green": (40, 150, 60),
    "blue": (35, 75, 200),
    "yellow": (235, 205, 40),
    "orange": (240, 130, 30),
    "purple": (120, 50, 160),
    "pink": (240, 120, 170),
    "black": (28, 28, 30),
    "white": (238, 238, 235),
    "grey": (128, 128, 128),
    "gray": (128, 128, 128),
    "brown": (115, 70, 38),
    "cyan": (40, 190, 200),
    "teal": (20, 128, 128),
    "beige": (225, 205, 165),
}

# name word -> (shape, size): "disc" size is the radius; "rect" size is (length, width), metres.
_KINDS: dict[str, tuple[str, float | tuple[float, float]]] = {
    "cup": ("disc", 0.040),
    "mug": ("disc", 0.042),
    "glass": ("disc", 0.035),
    "can": ("disc", 0.033),
    "bottle": ("disc", 0.035),
    "jar": ("disc", 0.045),
    "bowl": ("disc", 0.075),
    "plate": ("disc", 0.110),
    "lid": ("disc", 0.050),
    "ball": ("disc", 0.035),
    "apple": ("disc", 0.040),
    "box": ("rect", (0.16, 0.11)),
    "block": ("rect", (0.05, 0.05)),
    "cube": ("rect", (0.05, 0.05)),
    "sponge": ("rect", (0.10, 0.065)),
    "cloth": ("rect", (0.26, 0.20)),
    "towel": ("rect", (0.30, 0.20)),
    "rag": ("rect", (0.24, 0.18)),
    "napkin": ("rect", (0.20, 0.20)),
    "book": ("rect", (0.22, 0.15)),
    "phone": ("rect", (0.15, 0.075)),
    "tray": ("rect", (0.35, 0.25)),
}
_DEFAULT_KIND: tuple[str, tuple[float, float]] = ("rect", (0.10, 0.08))
_SOFT = {"cloth", "towel", "rag", "napkin"}


@dataclass(frozen=True)
class SceneObject:
    """One flat object on the table.

    ``centre`` is the footprint centre on the table top (scene frame, z = 0, metres); ``size`` is
    the radius for a ``"disc"`` and ``(length, width)`` for a ``"rect"``, whose length is along
    ``yaw_rad`` (about +z, from +x).
    """

    name: str
    kind: str  # the word that chose the shape ("cup", "box", ...), or "" when none matched
    shape: str  # "disc" or "rect"
    colour_rgb: tuple[int, int, int]
    centre: np.ndarray
    size: float | tuple[float, float]
    yaw_rad: float

    @property
    def radius_m(self) -> float:
        """Radius of the footprint's bounding circle."""
        if self.shape == "disc":
            return float(cast(float, self.size))
        return 0.5 * float(np.hypot(*cast(tuple[float, float], self.size)))


@dataclass(eq=False)
class Scene:
    """A generated workspace. Build with :meth:`generate`; treat as read-only afterwards."""

    seed: int
    table_size_m: tuple[float, float]
    texel_m: float
    texture: np.ndarray  # (rows, cols, 3) uint8 RGB, layout in the module docstring
    environment: np.ndarray  # (rows, cols, 3) uint8 RGB equirectangular, see module docstring
    objects: list[SceneObject]
    object_positions: dict[str, np.ndarray]
    # Mip levels of ``texture`` (level 0 is ``texture``): the renderer samples the level whose
    # texels are about one image pixel, so distant views neither alias nor shimmer in optical flow.
    texture_levels: list[np.ndarray] = field(repr=False, default_factory=list)
    # A calibration board printed on paper and lying on the table, when generated with one; its
    # pose ``T_world_board`` follows the board frame of :mod:`schemas.charuco`.
    board: CharucoSpec | None = None
    T_world_board: np.ndarray | None = None

    @classmethod
    def generate(
        cls,
        seed: int,
        objects: list[str],
        *,
        table_size_m: tuple[float, float] = (1.2, 0.8),
        texel_m: float = 0.0005,
        board: CharucoSpec | None = None,
        board_centre_m: tuple[float, float] = (0.0, 0.08),
    ) -> Scene:
        """A deterministic scene: same ``seed`` and ``objects`` give the same bytes.

        ``objects`` are names such as ``"red cup"``; a colour word in the name sets the colour and
        a kind word the shape (discs for cups, bowls, cans...; rectangles for boxes, cloths,
        sponges... and anything unknown). Duplicate names get ``"#2"``, ``"#3"``... in
        ``object_positions``.

        ``board``: also print this ChArUco board, axis-aligned, centred at ``board_centre_m``
        (x, y on the table top) on top of the objects; its square size must be a whole number of
        texels so that its corners lie exactly where ``T_world_board`` says. Without a board the
        scene is the same, byte for byte, as before boards existed.
        """
        rng = np.random.default_rng(seed)
        cols = round(table_size_m[0] / texel_m)
        rows = round(table_size_m[1] / texel_m)
        texture = _table_texture(rng, rows, cols, texel_m)
        placed = _place_objects(rng, objects, table_size_m)
        for obj in placed:
            _draw_object(texture, obj, rng, table_size_m, texel_m)
        T_world_board = None
        if board is not None:  # draws without the rng: the rest of the scene stays as it was
            T_world_board = _draw_board(texture, board, board_centre_m, table_size_m, texel_m)
        # Shading noise over everything, objects included, so that no region is perfectly flat.
        _modulate(texture, rng, texel_m)
        _draw_rim(texture, texel_m)
        positions = {obj.name: obj.centre.copy() for obj in placed}
        levels = [texture]
        while min(levels[-1].shape[:2]) > 64:
            levels.append(cv2.pyrDown(levels[-1]))
        return cls(
            seed=seed,
            table_size_m=(float(table_size_m[0]), float(table_size_m[1])),
            texel_m=float(texel_m),
            texture=texture,
            environment=_environment(rng),
            objects=placed,
            object_positions=positions,
            texture_levels=levels,
            board=board,
            T_world_board=T_world_board,
        )

    def H_world_texel(self, level: int = 0) -> np.ndarray:
        """3x3 map from texel ``(col, row, 1)`` of mip ``level`` to table-plane ``(x, y, 1)``.

        ``cv2.pyrDown`` keeps level-L pixel j centred on level-0 pixel ``2**L * j``: one scale.
        """
        s = self.texel_m
        k = 2.0**level
        sx, sy = self.table_size_m
        return np.array(
            [[s * k, 0.0, 0.5 * s - 0.5 * sx], [0.0, -s * k, 0.5 * sy - 0.5 * s], [0.0, 0.0, 1.0]]
        )

    def table_corners_world(self) -> np.ndarray:
        """(4, 3) table-top corners (scene frame, metres), counter-clockwise seen from above."""
        hx, hy = 0.5 * self.table_size_m[0], 0.5 * self.table_size_m[1]
        return np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])


# --- table texture ------------------------------------------------------------------------------


def _noise(rng: np.random.Generator, rows: int, cols: int, cell_rc: tuple[float, float]):
    """Smooth zero-mean noise (float32, std about 1) with features of ``cell_rc`` texels."""
    r = max(2, int(np.ceil(rows / cell_rc[0])) + 2)
    c = max(2, int(np.ceil(cols / cell_rc[1])) + 2)
    small = rng.standard_normal((r, c)).astype(np.float32)
    return cv2.resize(small, (cols, rows), interpolation=cv2.INTER_CUBIC)


def _fbm(rng: np.random.Generator, rows: int, cols: int, largest: float, smallest: float):
    """Multi-scale noise: octaves from ``largest`` down to ``smallest`` texels, 1/f-ish weights."""
    out = np.zeros((rows, cols), np.float32)
    cell, total = largest, 0.0
    while cell >= smallest:
        w = (cell / largest) ** 0.4
        out += w * _noise(rng, rows, cols, (cell, cell))
        total += w * w
        cell /= 2.0
    return out / np.sqrt(total)


def _table_texture(rng: np.random.Generator, rows: int, cols: int, texel_m: float) -> np.ndarray:
    """Wooden planks, then tiles, stains, paper scraps and pencil glyphs: corners at all scales."""
    px = 1.0 / texel_m  # texels per metre
    y = np.arange(rows, dtype=np.float32)[:, None]

    # Planks along x: each has its own tone and a grain whose phase wanders along the board.
    plank_w = int(rng.uniform(0.09, 0.13) * px)
    warp = _noise(rng, rows, cols, (0.02 * px, 0.35 * px)) * 2.0
    warp += 0.3 * _noise(rng, rows, cols, (0.004 * px, 0.06 * px))
    period = rng.uniform(0.003, 0.006) * px
    grain = 0.5 + 0.5 * np.sin(2.0 * np.pi * (y / period + warp))
    grain = grain**3  # thin dark late-wood lines on light early wood
    wood_light = np.array([196, 150, 102], np.float32)
    wood_dark = np.array([128, 84, 50], np.float32)
    lum = np.empty((rows, cols), np.float32)
    for r0 in range(0, rows, plank_w):
        lum[r0 : r0 + plank_w] = rng.uniform(0.8, 1.15)
    tex = (
        wood_light[None, None] * (1.0 - 0.45 * grain[..., None])
        + wood_dark * 0.45 * grain[..., None]
    )
    tex *= lum[..., None]
    img = np.clip(tex, 0, 255).astype(np.uint8)
    del tex, grain, warp
    seam = (60, 38, 22)
    for i, r0 in enumerate(range(0, rows, plank_w)):
        cv2.line(img, (0, r0), (cols - 1, r0), seam, max(1, int(0.0015 * px)), cv2.LINE_AA)
        # Staggered butt joints: short seams across the plank.
        x0 = rng.uniform(0.1, 0.5) * px + (i % 2) * 0.3 * px
        while x0 < cols:
            xi = int(x0)
            cv2.line(img, (xi, r0), (xi, r0 + plank_w), seam, max(1, int(0.0015 * px)))
            x0 += rng.uniform(0.5, 0.9) * px
    for _ in range(int(rng.integers(4, 9))):  # knots
        c = (int(rng.uniform(0, cols)), int(rng.uniform(0, rows)))
        a = rng.uniform(0.006, 0.015) * px
        for k in range(4, 0, -1):
            col = tuple(int(v) for v in wood_dark * (0.55 + 0.08 * k))
            axes = (int(a * k / 2.5), int(a * k / 4.0))
            cv2.ellipse(img, c, axes, 0, 0, 360, col, -1, cv2.LINE_AA)

    # A tiled place mat or two: hard straight edges and a regular grid of corners.
    for _ in range(2):
        w, h = rng.uniform(0.18, 0.3) * px, rng.uniform(0.14, 0.22) * px
        x0, y0 = rng.uniform(0, cols - w), rng.uniform(0, rows - h)
        tile = int(rng.uniform(0.015, 0.03) * px)
        c1, c2 = _random_colour(rng), _random_colour(rng)
        for j in range(int(h // tile)):
            for i in range(int(w // tile)):
                col = c1 if (i + j) % 2 == 0 else c2
                q0 = (int(x0 + i * tile), int(y0 + j * tile))
                cv2.rectangle(img, q0, (q0[0] + tile - 2, q0[1] + tile - 2), col, -1)

    # Soft stains (blended), then hard-edged scraps and marks (opaque).
    stains = np.zeros_like(img)
    stain_mask = np.zeros((rows, cols), np.uint8)
    for _ in range(int(rows * cols * texel_m**2 * 60)):
        c = (int(rng.uniform(0, cols)), int(rng.uniform(0, rows)))
        axes = (int(rng.uniform(0.01, 0.07) * px), int(rng.uniform(0.01, 0.05) * px))
        ang = rng.uniform(0, 180)
        cv2.ellipse(stains, c, axes, ang, 0, 360, _random_colour(rng), -1, cv2.LINE_AA)
        cv2.ellipse(stain_mask, c, axes, ang, 0, 360, int(rng.uniform(60, 140)), -1, cv2.LINE_AA)
    sigma = 0.003 * px
    stains = cv2.GaussianBlur(stains, (0, 0), sigma)
    alpha = cv2.GaussianBlur(stain_mask, (0, 0), sigma).astype(np.float32)[..., None] / 255.0
    img = (img * (1.0 - alpha) + stains * alpha).astype(np.uint8)
    del stains, alpha

    area_m2 = rows * cols * texel_m**2
    for _ in range(int(area_m2 * 350)):  # paper scraps and stickers, 1-6 cm
        _draw_scrap(img, rng, px)
    for _ in range(int(area_m2 * 2000)):  # glyphs, 2-15 mm: pencil notes, printed marks
        _draw_glyph(img, rng, px)
    for _ in range(int(area_m2 * 900)):  # specks, 1-3 mm
        c = (int(rng.uniform(0, cols)), int(rng.uniform(0, rows)))
        cv2.circle(img, c, max(1, int(rng.uniform(0.0005, 0.0015) * px)), _random_colour(rng), -1)
    for _ in range(int(area_m2 * 80)):  # scratches
        p0 = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
        p1 = p0 + rng.normal(0, 0.05 * px, 2)
        col = tuple(int(v) for v in rng.uniform(40, 230, 3))
        cv2.line(img, tuple(p0.astype(int)), tuple(p1.astype(int)), col, 1, cv2.LINE_AA)
    return img


def _random_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    hsv = np.array(
        [[[rng.integers(0, 180), rng.integers(40, 230), rng.integers(50, 245)]]], np.uint8
    )
    r, g, b = (int(v) for v in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])
    return r, g, b


def _draw_scrap(img: np.ndarray, rng: np.random.Generator, px: float) -> None:
    rows, cols = img.shape[:2]
    c = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
    size = rng.uniform(0.01, 0.06) * px
    kind = rng.integers(0, 3)
    col = _random_colour(rng)
    if kind == 0:  # rotated rectangle
        box = cv2.boxPoints((tuple(c), (size, size * rng.uniform(0.4, 1.0)), rng.uniform(0, 180)))
        cv2.fillConvexPoly(img, box.astype(np.int32), col, cv2.LINE_AA)
    elif kind == 1:  # irregular polygon (torn paper)
        n = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = size * rng.uniform(0.3, 0.6, n)
        pts = c + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], axis=1)
        cv2.fillPoly(img, [pts.astype(np.int32)], col, cv2.LINE_AA)
    else:  # a printed label: a rectangle with a few dark bars on it
        w, h = size, size * rng.uniform(0.4, 0.8)
        p0 = c - [w / 2, h / 2]
        cv2.rectangle(img, tuple(p0.astype(int)), tuple((p0 + [w, h]).astype(int)), col, -1)
        ink = tuple(int(v * 0.25) for v in col)
        for k in range(int(rng.integers(2, 5))):
            yk = p0[1] + h * (k + 1) / 6.0
            x1 = p0[0] + w * rng.uniform(0.4, 0.9)
            thick = max(1, int(h / 14))
            cv2.line(img, (int(p0[0] + w * 0.1), int(yk)), (int(x1), int(yk)), ink, thick)


_GLYPHS = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789#+*%&"


def _draw_glyph(img: np.ndarray, rng: np.random.Generator, px: float) -> None:
    rows, cols = img.shape[:2]
    height = rng.uniform(0.002, 0.015) * px
    scale = height / 22.0  # FONT_HERSHEY_SIMPLEX is about 22 px tall at scale 1
    text = "".join(rng.choice(list(_GLYPHS), int(rng.integers(1, 4))))
    org = (int(rng.uniform(0, cols)), int(rng.uniform(0, rows)))
    dark = rng.random() < 0.7
    col = tuple(int(v) for v in (rng.uniform(10, 70, 3) if dark else rng.uniform(180, 250, 3)))
    thick = max(1, int(height / 9))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, col, thick, cv2.LINE_AA)


def _modulate(img: np.ndarray, rng: np.random.Generator, texel_m: float) -> None:
    """Multiply in place by multi-scale luminance noise (about +-12 %)."""
    rows, cols = img.shape[:2]
    px = 1.0 / texel_m
    gain = 1.0 + 0.12 * _fbm(rng, rows, cols, 0.15 * px, max(2.0, 0.001 * px))
    gain8 = np.clip(gain * 128.0, 0, 255).astype(np.uint8)
    np.copyto(img, cv2.multiply(img, cv2.merge([gain8] * 3), scale=1.0 / 128.0))


def _draw_rim(img: np.ndarray, texel_m: float) -> None:
    """A dark edge band with a light bevel line, so the table ends visibly."""
    rows, cols = img.shape[:2]
    band = max(2, int(0.015 / texel_m))
    cv2.rectangle(img, (0, 0), (cols - 1, rows - 1), (70, 45, 28), 2 * band)
    bevel = max(1, int(0.002 / texel_m))
    cv2.rectangle(img, (band, band), (cols - 1 - band, rows - 1 - band), (215, 185, 150), bevel)


# --- calibration board -------------------------------------------------------------------------

_BOARD_MARGIN_M = 0.010  # white paper around the squares, so the outer black squares have an edge
_INK, _PAPER = 28, 232  # printed black and white, as the finger tags


def _draw_board(
    img: np.ndarray,
    spec: CharucoSpec,
    centre_m: tuple[float, float],
    table_size_m: tuple[float, float],
    texel_m: float,
) -> np.ndarray:
    """Print ``spec`` into the texture at one texel per board pixel; return ``T_world_board``."""
    px = spec.square_m / texel_m
    if abs(px - round(px)) > 1e-6:
        raise ValueError(
            f"board square {spec.square_m} m is not a whole number of {texel_m} m texels"
        )
    px, margin = int(round(px)), int(round(_BOARD_MARGIN_M / texel_m))
    paper = np.where(spec.image(px, margin) > 127, _PAPER, _INK).astype(np.uint8)
    rows, cols = img.shape[:2]
    # Texel (col, row) has its centre at x = (col + 0.5) * t - sx / 2: the squared area's corner
    # goes on a texel edge, so the board frame's origin is exactly at c0 * t - sx / 2.
    c0 = int(round((centre_m[0] + 0.5 * table_size_m[0]) / texel_m - 0.5 * spec.squares_x * px))
    r0 = int(round((0.5 * table_size_m[1] - centre_m[1]) / texel_m - 0.5 * spec.squares_y * px))
    top, left = r0 - margin, c0 - margin
    if top < 0 or left < 0 or top + paper.shape[0] > rows or left + paper.shape[1] > cols:
        raise ValueError(f"board centred at {centre_m} does not fit on the table")
    img[top : top + paper.shape[0], left : left + paper.shape[1]] = paper[..., None]
    # Board x runs with texture columns (world +x), board y with rows (world -y), so z = -z.
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[0, 3] = c0 * texel_m - 0.5 * table_size_m[0]
    T[1, 3] = 0.5 * table_size_m[1] - r0 * texel_m
    return T


# --- objects ------------------------------------------------------------------------------------


def _object_kind(name: str) -> tuple[str, str, float | tuple[float, float]]:
    words = re.findall(r"[a-z]+", name.lower())
    for w in reversed(words):  # the head noun is usually last: "coffee cup", "box of tea" aside
        singular = w[:-1] if w.endswith("s") and w[:-1] in _KINDS else w
        if singular in _KINDS:
            shape, size = _KINDS[singular]
            return singular, shape, size
    return "", *_DEFAULT_KIND


def _object_colour(name: str, rng: np.random.Generator) -> tuple[int, int, int]:
    for w in re.findall(r"[a-z]+", name.lower()):
        if w in COLOURS:
            return COLOURS[w]
    return _random_colour(rng)


def _place_objects(
    rng: np.random.Generator, names: list[str], table_size_m: tuple[float, float]
) -> list[SceneObject]:
    """Non-overlapping placement in the table's central area (best effort when crowded)."""
    hx, hy = 0.5 * table_size_m[0] - 0.12, 0.5 * table_size_m[1] - 0.10
    placed: list[SceneObject] = []
    seen: dict[str, int] = {}
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        key = name if seen[name] == 1 else f"{name}#{seen[name]}"
        kind, shape, size = _object_kind(name)
        colour = _object_colour(name, rng)
        yaw = float(rng.uniform(-np.pi, np.pi))
        obj = SceneObject(key, kind, shape, colour, np.zeros(3), size, yaw)
        best, best_gap = np.zeros(3), -np.inf  # the first candidate beats -inf
        for _ in range(300):
            c = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy), 0.0])
            gaps = [np.linalg.norm(c[:2] - o.centre[:2]) - o.radius_m for o in placed]
            gap = min(gaps, default=np.inf) - obj.radius_m
            if gap > best_gap:
                best, best_gap = c, float(gap)
            if gap > 0.03:
                break
        placed.append(SceneObject(key, kind, shape, colour, best, size, yaw))
    return placed


def _draw_object(
    img: np.ndarray,
    obj: SceneObject,
    rng: np.random.Generator,
    table_size_m: tuple[float, float],
    texel_m: float,
) -> None:
    px = 1.0 / texel_m
    shift = 4  # sub-texel precision for cv2 drawing
    one = 1 << shift
    cx = (obj.centre[0] + 0.5 * table_size_m[0]) * px - 0.5
    cy = (0.5 * table_size_m[1] - obj.centre[1]) * px - 0.5
    col = np.array(obj.colour_rgb, np.float64)
    dark = tuple(int(v) for v in col * 0.55)
    light = tuple(int(v) for v in np.minimum(col * 1.2 + 25, 255))
    centre_fx = (int(cx * one), int(cy * one))
    if obj.shape == "disc":
        r = float(cast(float, obj.size)) * px
        # Seen from above: a shadow, the outer wall, a light rim and the darker inside.
        shadow = (int((cx + 0.15 * r) * one), int((cy + 0.15 * r) * one))
        cv2.circle(img, shadow, int(r * 1.05 * one), (45, 35, 30), -1, cv2.LINE_AA, shift)
        cv2.circle(img, centre_fx, int(r * one), tuple(obj.colour_rgb), -1, cv2.LINE_AA, shift)
        cv2.circle(img, centre_fx, int(r * 0.86 * one), light, -1, cv2.LINE_AA, shift)
        cv2.circle(img, centre_fx, int(r * 0.78 * one), dark, -1, cv2.LINE_AA, shift)
        if obj.kind in ("cup", "mug"):  # a handle makes the orientation visible
            d = np.array([np.cos(obj.yaw_rad), -np.sin(obj.yaw_rad)])
            p0 = np.array([cx, cy]) + d * r * 0.95
            p1 = np.array([cx, cy]) + d * r * 1.45
            cv2.line(img, tuple(p0.astype(int)), tuple(p1.astype(int)), obj.colour_rgb, int(r / 4))
        return
    length, width = (v * px for v in cast(tuple[float, float], obj.size))
    ang = -np.rad2deg(obj.yaw_rad)  # texture rows run towards -y, which mirrors angles
    shadow_box = cv2.boxPoints(((cx + 0.01 * px, cy + 0.01 * px), (length, width), ang))
    cv2.fillConvexPoly(img, (shadow_box * one).astype(np.int32), (45, 35, 30), cv2.LINE_AA, shift)
    box = cv2.boxPoints(((cx, cy), (length, width), ang))
    cv2.fillConvexPoly(img, (box * one).astype(np.int32), obj.colour_rgb, cv2.LINE_AA, shift)
    if obj.kind in _SOFT:
        # Woven check pattern: stripes both ways, clipped to the cloth.
        layer = img.copy()
        u = np.array([np.cos(obj.yaw_rad), -np.sin(obj.yaw_rad)])
        v = np.array([-u[1], u[0]])
        step = 0.02 * px
        for axis, n, span in ((u, length, width), (v, width, length)):
            other = v if axis is u else u
            for k in range(1, int(n / step)):
                p = np.array([cx, cy]) + axis * (k * step - n / 2)
                a, b = p - other * span / 2, p + other * span / 2
                cv2.line(layer, tuple(a.astype(int)), tuple(b.astype(int)), dark, int(step / 5))
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, box.astype(np.int32), 255)
        cv2.copyTo(layer, mask, img)
    else:
        # A box seen from above: darker edges and a strip of tape across the lid.
        cv2.polylines(img, [box.astype(np.int32)], True, dark, max(1, int(0.004 * px)))
        u = np.array([np.cos(obj.yaw_rad), -np.sin(obj.yaw_rad)])
        a = np.array([cx, cy]) - u * length / 2
        b = np.array([cx, cy]) + u * length / 2
        cv2.line(img, tuple(a.astype(int)), tuple(b.astype(int)), light, max(1, int(width / 6)))
        for _ in range(int(rng.integers(2, 5))):  # printed marks on the box
            off = np.array([cx, cy]) + rng.uniform(-0.3, 0.3, 2) * [length, width]
            cv2.putText(
                img, "UMI", tuple(off.astype(int)), cv2.FONT_HERSHEY_SIMPLEX, width / 120.0, dark, 2
            )


# --- environment --------------------------------------------------------------------------------


def _environment(rng: np.random.Generator, rows: int = 256, cols: int = 1024) -> np.ndarray:
    """Room seen from the table: bright ceiling, walls with windows/doors/posters, tiled floor."""
    polar = (np.arange(rows, dtype=np.float32) + 0.5) / rows * np.pi  # 0 = up
    elev = 0.5 * np.pi - polar
    env = np.empty((rows, cols, 3), np.float32)
    ceiling = np.array([228, 226, 220], np.float32)
    wall = np.array(_random_colour(rng), np.float32) * 0.3 + np.array([175, 170, 160]) * 0.7
    floor = np.array([92, 84, 78], np.float32)
    for r in range(rows):
        e = elev[r]
        if e > np.deg2rad(50):
            env[r] = ceiling
        elif e > np.deg2rad(-25):
            t = (e + np.deg2rad(25)) / np.deg2rad(75)  # walls: darker towards the floor
            env[r] = wall * (0.7 + 0.3 * t)
        else:
            env[r] = floor * (0.8 + 0.2 * (e + 0.5 * np.pi) / (0.5 * np.pi))
    env *= (1.0 + 0.05 * _fbm(rng, rows, cols, 64, 2))[..., None]
    img = np.clip(env, 0, 255).astype(np.uint8)

    def row_of(elev_deg: float) -> int:
        return int((90.0 - elev_deg) / 180.0 * rows)

    for _ in range(int(rng.integers(10, 18))):  # wall features
        c0 = int(rng.uniform(0, cols))
        w = int(rng.uniform(0.03, 0.09) * cols)
        kind = rng.integers(0, 3)
        if kind == 0:  # window: bright, with mullions
            r0, r1 = row_of(rng.uniform(35, 45)), row_of(rng.uniform(5, 15))
            cv2.rectangle(img, (c0, r0), (c0 + w, r1), (250, 250, 245), -1)
            cv2.line(img, (c0 + w // 2, r0), (c0 + w // 2, r1), (120, 120, 120), 2)
            cv2.line(img, (c0, (r0 + r1) // 2), (c0 + w, (r0 + r1) // 2), (120, 120, 120), 2)
        elif kind == 1:  # door
            r0, r1 = row_of(rng.uniform(30, 40)), row_of(-25)
            cv2.rectangle(img, (c0, r0), (c0 + w // 2, r1), (110, 72, 45), -1)
        else:  # poster / shelf with things on it
            r0, r1 = row_of(rng.uniform(20, 35)), row_of(rng.uniform(0, 10))
            cv2.rectangle(img, (c0, r0), (c0 + w, r1), _random_colour(rng), -1)
            for _ in range(6):
                p = (int(c0 + rng.uniform(0, w)), int(rng.uniform(r0, r1)))
                cv2.circle(img, p, int(rng.uniform(2, 6)), _random_colour(rng), -1)
    # Floor tiles: lines of constant azimuth and of constant depression angle.
    for c in range(0, cols, cols // 32):
        cv2.line(img, (c, row_of(-25)), (c, rows - 1), (70, 64, 60), 1)
    for e in (-30, -36, -44, -55, -70):
        r = row_of(e)
        cv2.line(img, (0, r), (cols - 1, r), (70, 64, 60), 1)
    return img

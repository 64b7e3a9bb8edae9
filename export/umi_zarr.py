"""``umi export umi-zarr``: episodes as UMI's diffusion-policy replay buffer (``dataset.zarr.zip``).

The layout is ``schemas/export_umi_zarr.md`` (and UMI's ``07_generate_replay_buffer.py``): a zarr
format 2 group in a ``zarr.ZipStore``, ``data/robot{i}_*`` per arm and ``data/camera{j}_rgb`` per
wrist camera, ``meta/episode_ends``. Conventions, stated once:

- robot / camera index: the arms the episodes have, right first (UMI: "right=0; left=1").
- poses: ``T_world_tcp`` of the episode (metres, world = our static reference frame), as
  position + rotation vector (axis-angle, radians); ``demo_start_pose`` / ``demo_end_pose`` are
  the first / last valid frame's pose of the demonstration (a labelled clip, or the whole
  episode), repeated on every frame of each replay-buffer episode cut from it.
- replay-buffer episodes: the runs of frames where every arm's pose and width are valid, at least
  ``min_frames`` long (UMI's ``min_episode_length``), so no NaN reaches the buffer.
- images: the largest centred square of the frame (full height), ``cv2.INTER_AREA`` to 224x224
  RGB, JPEG XL as UMI writes it (lossy ``level=99``, ``numthreads=1``, one frame per chunk).

The file is written under a temporary name beside ``-o`` and renamed when complete.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer
from scipy.spatial.transform import Rotation

from export.frames import ExportInputError, find_labels, read_export_episode, read_labels
from schemas import mcap_format as M
from schemas.atomic import atomic_path
from schemas.cli import EXIT_FAILED, EXIT_OK, LabelsDirOption, console, progress_bar, user_errors
from schemas.episode_read import Episode, iter_camera_frames
from schemas.errors import MissingExtra
from schemas.labels import LabelsDocument
from schemas.versioning import software_version

__all__ = [
    "IMAGE_SIZE",
    "JPEGXL_CONFIG",
    "ExportError",
    "Demo",
    "UmiZarrAccount",
    "plan_demos",
    "valid_runs",
    "pose6",
    "square_resize",
    "register_jpegxl",
    "export_umi_zarr",
    "umi_zarr_command",
]

IMAGE_SIZE = 224  # UMI's out_res (224, 224)
MIN_FRAMES = 24  # UMI's min_episode_length
# The compressor config exactly as UMI's own numcodecs wrapper (diffusion_policy/codecs/
# imagecodecs_numcodecs.py, JpegXl(level=99, numthreads=1)) stores it in .zarray: the same keys,
# so UMI's JpegXl(**config) and imagecodecs' Jpegxl(**config) both rebuild it. ``lossless`` is
# False there (bool(None)); the current imagecodecs wrapper would make None lossless.
JPEGXL_CONFIG: dict[str, Any] = {
    "id": "imagecodecs_jpegxl",
    "level": 99,
    "effort": None,
    "distance": None,
    "lossless": False,
    "decodingspeed": None,
    "photometric": None,
    "planar": None,
    "usecontainer": None,
    "index": None,
    "keeporientation": None,
    "numthreads": 1,
}
EXTRA = "export"
LOWDIM_CHUNK_BYTES = 1 << 20  # rows per chunk of the low-dimensional arrays: about 1 MiB


# Bad input for an export (the message names the file and field): the stage's one input error.
ExportError = ExportInputError


# --- optional packages ------------------------------------------------------------------------


def _zarr() -> Any:
    try:
        import zarr
    except ImportError:
        raise MissingExtra("umi export umi-zarr", EXTRA, "zarr (2.x)") from None
    if int(zarr.__version__.split(".")[0]) != 2:
        raise ExportError(
            f"umi export umi-zarr writes zarr format 2 with zarr 2.x (UMI pins 2.16, RDT2 2.18), "
            f"and zarr {zarr.__version__} is installed: pip install 'zarr>=2.16,<3'"
        )
    return zarr


def register_jpegxl() -> None:
    """Register imagecodecs' JPEG XL codec with numcodecs (what UMI's ``register_codecs()`` does),
    so that zarr can write and read ``imagecodecs_jpegxl`` chunks."""
    try:
        import imagecodecs
        from imagecodecs.numcodecs import register_codecs
    except ImportError:
        raise MissingExtra("umi export umi-zarr", EXTRA, "imagecodecs") from None
    if not imagecodecs.JPEGXL.available:
        raise ExportError("the installed imagecodecs was built without JPEG XL (libjxl)")
    register_codecs(codecs=[JPEGXL_CONFIG["id"]], verbose=False)


def _jpegxl_compressor() -> Any:
    """The codec object for ``data/camera{j}_rgb``, whose stored config is :data:`JPEGXL_CONFIG`."""
    from imagecodecs import numcodecs as codecs

    # imagecodecs calls the class Jpegxl today, JpegXl in older releases (and in UMI's copy).
    base: Any = getattr(codecs, "Jpegxl", None) or getattr(codecs, "JpegXl")  # noqa: B009
    keys = tuple(k for k in JPEGXL_CONFIG if k != "id")

    class UmiJpegXl(base):
        def get_config(self) -> dict[str, Any]:
            return {"id": self.codec_id, **{k: getattr(self, k) for k in keys}}

    return UmiJpegXl(**{k: JPEGXL_CONFIG[k] for k in keys})


# --- what goes into the buffer ----------------------------------------------------------------


def pose6(T: np.ndarray) -> np.ndarray:
    """(n, 4, 4) -> (n, 6) float64: position (m), then rotation vector (axis-angle, rad), as
    UMI's ``mat_to_pose``."""
    T = np.asarray(T, dtype=np.float64)
    rotvec = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec()
    return np.concatenate([T[..., :3, 3].reshape(-1, 3), rotvec], axis=1)


def square_resize(rgb: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """The largest centred square of ``rgb`` (full height for a landscape frame), resized to
    ``size`` x ``size`` with ``cv2.INTER_AREA``: UMI's ``get_image_transform`` at crop ratio 1."""
    h, w = rgb.shape[:2]
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    return cv2.resize(rgb[y : y + s, x : x + s], (size, size), interpolation=cv2.INTER_AREA)


def valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """Maximal half-open runs ``[a, b)`` of True in a bool array."""
    v = np.concatenate([[False], np.asarray(valid, bool), [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(v))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


@dataclass
class Demo:
    """One replay-buffer episode: consecutive frames of one episode, all valid."""

    episode: Episode
    frame_start: int  # half-open episode frame range
    frame_end: int
    clip_id: str  # the labelled clip it was cut from, "" for a whole episode
    start_pose: dict[str, np.ndarray]  # side -> (6,) demo start pose
    end_pose: dict[str, np.ndarray]

    @property
    def n_frames(self) -> int:
        return self.frame_end - self.frame_start


def plan_demos(
    ep: Episode, labels: LabelsDocument | None, min_frames: int = MIN_FRAMES
) -> tuple[list[Demo], Counter[str]]:
    """The replay-buffer episodes of one episode, and the frames left out by reason.

    A demonstration is each labelled clip (``labels`` given) or the whole episode; it is cut at
    frames where any arm's pose or width is not valid, and runs shorter than ``min_frames`` are
    left out. Its start / end pose is its first / last valid frame's, as in UMI's
    ``06_generate_dataset_plan.py``.
    """
    n = ep.n_frames
    valid = np.ones(n, bool)
    for arm in ep.arms.values():
        valid &= arm.valid
    dropped: Counter[str] = Counter()
    if labels is not None:
        spans = sorted((c.frame_start, c.frame_end, c.clip_id) for c in labels.clips)
        covered = np.zeros(n, bool)
        for a, b, _ in spans:
            covered[a:b] = True
        dropped["outside every labelled clip"] += int((~covered).sum())
    else:
        spans = [(0, n, "")]
    demos: list[Demo] = []
    for a, b, clip_id in spans:
        ok = np.flatnonzero(valid[a:b])
        if ok.size == 0:
            dropped["pose or width not valid"] += b - a
            continue
        first, last = a + int(ok[0]), a + int(ok[-1])
        start = {s: pose6(arm.T_world_tcp[first])[0] for s, arm in ep.arms.items()}
        end = {s: pose6(arm.T_world_tcp[last])[0] for s, arm in ep.arms.items()}
        dropped["pose or width not valid"] += int((b - a) - ok.size)
        for ra, rb in valid_runs(valid[a:b]):
            if rb - ra < min_frames:
                dropped[f"valid run shorter than {min_frames} frames"] += rb - ra
                continue
            demos.append(Demo(ep, a + ra, a + rb, clip_id, start, end))
    return demos, +dropped


# --- inputs -----------------------------------------------------------------------------------


def _episode_paths(inputs: Sequence[Path]) -> list[Path]:
    paths: list[Path] = []
    for p in inputs:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise ExportError(f"{p}: a folder without episode .mcap files")
            paths += found
        elif p.is_file():
            paths.append(p)
        else:
            raise ExportError(f"{p}: no such episode file or folder")
    seen: set[Path] = set()
    unique = []
    for p in paths:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def _labels_for(ep: Episode, labels_dir: Path | None) -> tuple[LabelsDocument | None, Path | None]:
    p = find_labels(ep.path, ep.episode_id, labels_dir)
    return (None, None) if p is None else (read_labels(p, ep), p)


# --- the export -------------------------------------------------------------------------------

Progress = Callable[[str, int, int], None]


@dataclass
class UmiZarrAccount:
    """What an export wrote and left out."""

    out: Path
    robots: list[str]  # robot{i} -> side
    cameras: list[str]  # camera{j} -> side
    frames: int = 0
    episode_ends: list[int] = field(default_factory=list)
    sources: list[dict[str, Any]] = field(default_factory=list)  # per replay-buffer episode
    dropped: dict[str, dict[str, int]] = field(default_factory=dict)  # episode -> reason -> n
    unlabelled: list[str] = field(default_factory=list)  # episodes exported whole
    empty: list[str] = field(default_factory=list)  # episodes that gave no replay-buffer episode

    @property
    def ok(self) -> bool:
        return not self.empty

    def as_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "frames": self.frames,
            "episodes": len(self.episode_ends),
            "episode_ends": list(self.episode_ends),
            "robots": {f"robot{i}": s for i, s in enumerate(self.robots)},
            "cameras": {f"camera{j}": f"{s}_camera" for j, s in enumerate(self.cameras)},
            "sources": list(self.sources),
            "dropped": {e: dict(d) for e, d in self.dropped.items()},
            "unlabelled": list(self.unlabelled),
            "empty": list(self.empty),
        }


def _lowdim_chunks(shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    row = int(np.prod(shape[1:], dtype=np.int64)) * itemsize
    return (max(1, min(shape[0], LOWDIM_CHUNK_BYTES // max(row, 1))), *shape[1:])


def _check_layout(episodes: list[Episode]) -> tuple[list[str], list[str]]:
    first = episodes[0]
    robots = [s for s in M.SIDES if s in first.arms]
    cameras = [s for s in M.SIDES if s in first.cameras]
    for ep in episodes:
        if [s for s in M.SIDES if s in ep.arms] != robots:
            raise ExportError(
                f"{ep.path}: arms {sorted(ep.arms)} but {first.path} has {robots}: a replay "
                "buffer has the same robots in every episode; export them separately"
            )
        if [s for s in M.SIDES if s in ep.cameras] != cameras:
            raise ExportError(
                f"{ep.path}: cameras {sorted(ep.cameras)} but {first.path} has {cameras}"
            )
    if not cameras:
        raise ExportError(f"{first.path}: no camera topic (/right_camera/video or /image)")
    return robots, cameras


def export_umi_zarr(
    inputs: Sequence[str | os.PathLike[str]],
    out_path: str | os.PathLike[str],
    *,
    labels_dir: str | os.PathLike[str] | None = None,
    min_frames: int = MIN_FRAMES,
    jobs: int = 1,
    progress: Progress | None = None,
) -> UmiZarrAccount:
    """Write ``inputs`` (episode .mcap files or folders of them) as one UMI replay buffer at
    ``out_path`` (``*.zarr.zip``, which must not exist). Every input is read and checked before
    anything is written; the zip appears whole or not at all."""
    zarr = _zarr()
    register_jpegxl()
    out_path = Path(out_path)
    if out_path.exists():
        raise ExportError(f"{out_path}: already exists; remove it or choose another -o")
    if not out_path.parent.is_dir():
        raise ExportError(f"{out_path.parent}: no such folder for -o")
    if min_frames < 1:
        raise ExportError(f"--min-frames: must be at least 1, got {min_frames}")
    ldir = Path(labels_dir) if labels_dir is not None else None
    if ldir is not None and not ldir.is_dir():
        raise ExportError(f"--labels-dir: {ldir} is not a folder")
    paths = _episode_paths([Path(p) for p in inputs])  # in the order given: the buffer's order
    if not paths:
        raise ExportError("no episodes given")
    progress = progress or (lambda *_: None)

    episodes = []
    for i, p in enumerate(paths):
        episodes.append(read_export_episode(p))
        progress("reading", i + 1, len(paths))
    robots, cameras = _check_layout(episodes)
    account = UmiZarrAccount(out_path, robots, cameras)
    demos: list[Demo] = []
    for ep in episodes:
        doc, _ = _labels_for(ep, ldir)
        if doc is None:
            account.unlabelled.append(ep.episode_id)
        got, dropped = plan_demos(ep, doc, min_frames)
        if dropped:
            account.dropped[ep.episode_id] = dict(dropped)
        if not got:
            account.empty.append(ep.episode_id)
        demos += got
    if not demos:
        raise ExportError(
            f"no frames to export: every episode's valid runs are shorter than {min_frames} "
            "frames (or outside its labelled clips)"
        )
    n = sum(d.n_frames for d in demos)
    ends = np.cumsum([d.n_frames for d in demos]).astype(np.int64)
    account.frames, account.episode_ends = n, ends.tolist()
    starts = ends - np.array([d.n_frames for d in demos])
    for d, s in zip(demos, starts, strict=True):
        account.sources.append(
            {
                "episode_id": d.episode.episode_id,
                "file": d.episode.path.name,
                "clip_id": d.clip_id,
                "frame_start": d.frame_start,
                "frame_end": d.frame_end,
                "buffer_start": int(s),
            }
        )

    with atomic_path(out_path) as tmp:
        store = zarr.ZipStore(str(tmp), mode="w")  # ZIP_STORED, as UMI's ReplayBuffer reads it
        try:
            root = zarr.group(store=store)
            root.attrs["umi_pipeline"] = {
                "software_version": software_version(),
                "format": "schemas/export_umi_zarr.md",
                "robots": account.as_dict()["robots"],
                "cameras": account.as_dict()["cameras"],
                "sources": account.sources,
            }
            data = root.require_group("data")
            meta = root.require_group("meta")
            meta.array("episode_ends", ends, dtype=np.int64, compressor=None)
            _write_lowdim(data, demos, robots)
            _write_images(data, demos, cameras, starts, jobs, progress, n)
        finally:
            store.close()
        _check_zip(tmp, out_path)
    return account


def _write_lowdim(data: Any, demos: list[Demo], robots: list[str]) -> None:
    for i, side in enumerate(robots):
        pose = np.concatenate(
            [pose6(d.episode.arms[side].T_world_tcp[d.frame_start : d.frame_end]) for d in demos]
        )
        width = np.concatenate(
            [d.episode.arms[side].width_m[d.frame_start : d.frame_end] for d in demos]
        )
        start = np.concatenate([np.tile(d.start_pose[side], (d.n_frames, 1)) for d in demos])
        end = np.concatenate([np.tile(d.end_pose[side], (d.n_frames, 1)) for d in demos])
        arrays = {
            f"robot{i}_eef_pos": pose[:, :3].astype(np.float32),
            f"robot{i}_eef_rot_axis_angle": pose[:, 3:].astype(np.float32),
            f"robot{i}_gripper_width": width[:, None].astype(np.float32),
            f"robot{i}_demo_start_pose": start,  # float64, as UMI's 07 writes them
            f"robot{i}_demo_end_pose": end,
        }
        for name, a in arrays.items():
            if not np.isfinite(a).all():  # valid frames only: a bug if not
                raise AssertionError(f"{name}: non-finite values in valid frames")
            data.array(
                name, a, chunks=_lowdim_chunks(a.shape, a.itemsize), compressor=None, dtype=a.dtype
            )


def _camera_frames(
    demos: list[Demo], side: str, starts: np.ndarray
) -> Iterator[tuple[int, np.ndarray]]:
    """(buffer index, rgb) of every demo frame of one camera, decoding each episode once."""
    by_episode: dict[Path, tuple[Episode, dict[int, int]]] = {}
    for d, s in zip(demos, starts, strict=True):
        _, where = by_episode.setdefault(d.episode.path, (d.episode, {}))
        for k in range(d.frame_start, d.frame_end):
            where[k] = int(s) + (k - d.frame_start)
    for ep, where in by_episode.values():
        seen = 0
        for k, rgb in iter_camera_frames(ep.path, side, ep.t_ns, frames=where):
            seen += 1
            yield where[k], rgb
        if seen != len(where):
            raise ExportError(
                f"{ep.path}: {M.topic(side, ep.cameras[side])} decoded {seen} of the "
                f"{len(where)} frames wanted"
            )


def _write_images(
    data: Any,
    demos: list[Demo],
    cameras: list[str],
    starts: np.ndarray,
    jobs: int,
    progress: Progress,
    n: int,
) -> None:
    compressor = _jpegxl_compressor()
    shape = (n, IMAGE_SIZE, IMAGE_SIZE, 3)
    arrays = [
        data.create(
            f"camera{j}_rgb",
            shape=shape,
            chunks=(1, *shape[1:]),
            dtype=np.uint8,
            compressor=compressor,
            fill_value=0,
        )
        for j in range(len(cameras))
    ]
    total, done = n * len(cameras), 0
    # One frame per chunk, each written once: the JPEG XL encodes run in parallel threads
    # (imagecodecs releases the GIL), a bounded number in flight.
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        pending: list[Future[None]] = []

        def put(arr: Any, idx: int, rgb: np.ndarray) -> None:
            arr[idx] = square_resize(rgb)

        for arr, side in zip(arrays, cameras, strict=True):
            for idx, rgb in _camera_frames(demos, side, starts):
                pending.append(pool.submit(put, arr, idx, rgb))
                if len(pending) >= 4 * max(1, jobs):
                    pending.pop(0).result()
                    done += 1
                    progress("images", done, total)
        for f in pending:
            f.result()
            done += 1
            progress("images", done, total)


def _check_zip(tmp: Path, out_path: Path) -> None:
    """The zip is whole and has no duplicate member (each chunk was written exactly once)."""
    with zipfile.ZipFile(tmp) as z:
        names = z.namelist()
    dupes = [k for k, c in Counter(names).items() if c > 1]
    if dupes:
        raise AssertionError(f"{out_path}: members written twice: {dupes[:5]}")


# --- command line -----------------------------------------------------------------------------

HELP = "\n\n".join(
    [
        "Write episodes as UMI's diffusion-policy replay buffer (dataset.zarr.zip, zarr format 2).",
        "data/robot{i}_eef_pos, _eef_rot_axis_angle, _gripper_width, _demo_start_pose, "
        "_demo_end_pose per arm (robot0 = right, robot1 = left; world = the static reference "
        "frame) and data/camera{j}_rgb (224x224 JPEG XL, camera0 = right wrist camera), "
        "meta/episode_ends. Layout: schemas/export_umi_zarr.md.",
        "With labels (beside each episode, or --labels-dir) each labelled clip is one "
        "demonstration; without, the whole episode. Demonstrations are cut where a pose or "
        "width is not valid; runs shorter than --min-frames are left out and counted.",
        "Exits 0 when every episode gave frames, 1 when some gave none (listed), 2 on bad input "
        "(nothing is written).",
    ]
)


@user_errors
def umi_zarr_command(
    episodes: Annotated[
        list[Path],
        typer.Argument(help="Episode .mcap files, or folders of them.", show_default=False),
    ],
    out_path: Annotated[
        Path,
        typer.Option("-o", "--out", help="The replay buffer to write: dataset.zarr.zip (new)."),
    ],
    labels_dir: LabelsDirOption = None,
    min_frames: Annotated[
        int, typer.Option(help="Shortest replay-buffer episode (UMI's min_episode_length).")
    ] = MIN_FRAMES,
    jobs: Annotated[
        int, typer.Option("--jobs", "-j", help="Threads encoding JPEG XL images.")
    ] = max(1, min(4, os.cpu_count() or 1)),
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the account as JSON on stdout.")
    ] = False,
) -> None:
    with progress_bar(console) as progress:
        account = export_umi_zarr(
            episodes,
            out_path,
            labels_dir=labels_dir,
            min_frames=min_frames,
            jobs=jobs,
            progress=progress,
        )
    _report(account)
    if json_out:
        print(json.dumps(account.as_dict(), indent=2))
    raise typer.Exit(EXIT_OK if account.ok else EXIT_FAILED)


umi_zarr_command.__doc__ = HELP  # typer shows the docstring as the command's help


def _report(account: UmiZarrAccount) -> None:
    robots = ", ".join(f"robot{i}={s}" for i, s in enumerate(account.robots))
    cams = ", ".join(f"camera{j}={s}_camera" for j, s in enumerate(account.cameras))
    console.print(
        f"wrote [bold]{account.out}[/]: {account.frames} frames in "
        f"{len(account.episode_ends)} replay-buffer episodes ({robots}; {cams})",
        highlight=False,
    )
    if account.unlabelled:
        console.print(
            f"  {len(account.unlabelled)} episode(s) without labels, exported whole",
            highlight=False,
        )
    for ep, reasons in account.dropped.items():
        for why, k in reasons.items():
            console.print(f"  [yellow]left out[/] {ep}: {k} frames, {why}", highlight=False)
    for ep in account.empty:
        console.print(f"  [red]no frames[/] {ep}", highlight=False)

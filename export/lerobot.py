"""Episodes -> a LeRobot dataset, format v3.0 (``schemas/export_lerobot_v3.md`` is the reference).

One pass per episode: read its frames (:mod:`export.frames`), append its rows to the current data
Parquet file, its camera frames to the current MP4 of each camera (passed through or encoded,
:mod:`export.video`), and its statistics; then the metadata. Everything is written under a
temporary sibling folder that is renamed to ``-o DIR`` at the end (``schemas.atomic``): a failed
export leaves nothing behind. Bad input stops the export before anything is written where it can
be checked up front (missing labels, unreadable MCAP, a wrong frame rate, a camera that changes
resolution), and otherwise when that episode is read, with the same message and no output.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from export.frames import (
    EpisodeFrames,
    ExportInputError,
    decode_only_inside,
    find_labels,
    needed_for_decoding,
    read_frames,
)
from export.stats import ImageStats, sample_indices, to_json, vector_stats
from export.video import ENCODERS, Mp4Writer, parameter_sets, video_info
from schemas import mcap_format as M
from schemas.atomic import atomic_directory
from schemas.episode_inputs import EpisodeInput, find_episodes, select

__all__ = [
    "CODEBASE_VERSION",
    "LeRobotOptions",
    "ExportSummary",
    "state_names",
    "video_key",
    "export_lerobot",
]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CAMERA_ORDER = ("left", "right")  # video keys in this order (RDT2's image is left|right too)
ARM_FIELDS = (
    "tcp_x_m",
    "tcp_y_m",
    "tcp_z_m",
    "tcp_qx",
    "tcp_qy",
    "tcp_qz",
    "tcp_qw",
    "gripper_width_m",
)
FPS_TOLERANCE = 0.05  # an episode's median frame period may differ from 1/fps by 5 %

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class LeRobotOptions:
    fps: int = 30
    video_codec: str = "h264"  # "h264": pass through where possible, else libx264; "av1": libsvtav1
    labels_dir: Path | None = None
    require_labels: bool = True  # False: an unlabelled episode's task is its session's brief
    where: str | None = None
    chunks_size: int = 1000  # files per chunk folder
    data_files_size_in_mb: float = 100.0
    video_files_size_in_mb: float = 200.0
    threads: int = 0  # FFmpeg threads per decoder / encoder (0: FFmpeg chooses)


@dataclass
class ExportSummary:
    out_dir: Path
    episodes: int = 0
    frames: int = 0
    tasks: int = 0
    filtered: dict[str, str] = field(default_factory=dict)  # episode id -> why (--where)
    unlabelled: list[str] = field(default_factory=list)  # exported with the task brief
    # video key -> {"passthrough": episodes, "encoded": episodes, "reasons": {why: episodes}}
    video: dict[str, dict[str, Any]] = field(default_factory=dict)
    files: dict[str, int] = field(default_factory=dict)  # "data" / video key -> file count
    time_gaps: int = 0  # frames whose exposure spacing differs from 1/fps by over half a period
    frames_decoded: int = 0
    packets_not_decoded: int = 0  # copied messages no sampled frame needed (stats: a sample)
    frames_sampled: int = 0  # camera frames converted to RGB for the image statistics
    frames_encoded: int = 0
    packets_copied: int = 0
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["out_dir"] = str(self.out_dir)
        return d


def state_names(arms: tuple[str, ...]) -> list[str]:
    """Names of ``observation.state`` / ``action``: per arm, position (m), quaternion x y z w,
    gripper width (m)."""
    return [f"{arm}_{f}" for arm in arms for f in ARM_FIELDS]


def video_key(side: str) -> str:
    return f"observation.images.{side}"


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's ``update_chunk_file_indices``."""
    return (chunk + 1, 0) if file >= chunks_size - 1 else (chunk, file + 1)


def _state(fr: EpisodeFrames) -> np.ndarray:
    cols = []
    for arm in fr.arms:
        cols += [fr.position_m[arm], fr.quat_xyzw[arm], fr.width_m[arm][:, None]]
    return np.concatenate(cols, axis=1).astype(np.float32)


def _fixed_list(a: np.ndarray, t: pa.DataType) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(a.ravel(), type=t), a.shape[1])


# --- checking the inputs up front -----------------------------------------------------------


@dataclass
class _Planned:
    item: EpisodeInput
    labels: Path | None


def _plan(items: list[EpisodeInput], options: LeRobotOptions) -> list[_Planned]:
    missing = []
    planned = []
    for item in items:
        try:
            M.read_episode_info(item.path)
        except Exception as exc:
            raise ExportInputError(f"{item.path}: not a readable episode MCAP: {exc}") from None
        labels = find_labels(item.path, item.episode_id, options.labels_dir)
        if labels is None and options.require_labels:
            missing.append(item)
        planned.append(_Planned(item, labels))
    if missing:
        where = f"in {options.labels_dir}" if options.labels_dir else "beside the episode"
        names = ", ".join(i.episode_id for i in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise ExportInputError(
            f"{len(missing)} episode(s) have no labels sidecar ({where}): {names} "
            f"(first: {missing[0].path}); LeRobot needs a task per frame: label them with "
            "`umi annotate tasks/steps`, or pass --unlabelled brief to use each session's task "
            "brief as the task"
        )
    return planned


def _check_fps(fr: EpisodeFrames, fps: int) -> int:
    """Refuse an episode recorded at another rate; return its frames with a time gap."""
    if fr.n_frames < 2:
        return 0
    dt = np.diff(fr.t_ns) / 1e9
    period = float(np.median(dt))
    if abs(period * fps - 1) > FPS_TOLERANCE:
        raise ExportInputError(
            f"{fr.episode.path}: recorded at {1 / period:.2f} Hz (median frame period "
            f"{period * 1e3:.2f} ms), but --fps is {fps}"
        )
    return int(np.sum(np.abs(dt * fps - 1) > 0.5))


# --- the writer -------------------------------------------------------------------------------


class _Videos:
    """The open MP4 of one camera, rolled at the size limit or when the stream changes."""

    def __init__(self, root: Path, key: str, options: LeRobotOptions, summary: ExportSummary):
        self.root, self.key, self.options, self.summary = root, key, options, summary
        self.writer: Mp4Writer | None = None
        self.chunk, self.file = 0, -1
        self.files = 0
        self.shape: tuple[int, int] | None = None
        self.first_path: Path | None = None
        self.stats = ImageStats()

    def _open(self, mode: str, **kw: Any) -> Mp4Writer:
        if self.writer is not None:
            self.writer.close()
        if self.file < 0:
            self.chunk, self.file = 0, 0
        else:
            self.chunk, self.file = _next_file(self.chunk, self.file, self.options.chunks_size)
        path = self.root / VIDEO_PATH.format(
            video_key=self.key, chunk_index=self.chunk, file_index=self.file
        )
        self.first_path = self.first_path or path
        self.files += 1
        self.writer = Mp4Writer(path, self.options.fps, mode, threads=self.options.threads, **kw)
        return self.writer

    def _writer_for(self, mode: str, expected_bytes: int, **kw: Any) -> Mp4Writer:
        w = self.writer
        limit = self.options.video_files_size_in_mb * 1e6
        if (
            w is None
            or w.mode != mode
            or (mode == "passthrough" and w.signature != parameter_sets(kw["first_keyframe"]))
            or (w.slots and w.bytes + expected_bytes >= limit)
        ):
            w = self._open(mode, **kw)
        return w

    def _check_shape(self, fr: EpisodeFrames, h: int, w: int) -> None:
        if self.shape is None:
            self.shape = (h, w)
        elif self.shape != (h, w):
            raise ExportInputError(
                f"{fr.episode.path}: camera {self.key} is {w}x{h}, earlier episodes' is "
                f"{self.shape[1]}x{self.shape[0]}: one video feature has one resolution"
            )

    def _count(self, mode: str, reason: str) -> None:
        v = self.summary.video.setdefault(self.key, {"passthrough": 0, "encoded": 0, "reasons": {}})
        v["passthrough" if mode == "passthrough" else "encoded"] += 1
        if reason:
            v["reasons"][reason] = v["reasons"].get(reason, 0) + 1

    def add_episode(self, fr: EpisodeFrames, side: str) -> tuple[dict[str, Any], ImageStats]:
        """Write one episode's frames of camera ``side``; its row fields and image statistics."""
        n = fr.n_frames
        sampled = set(sample_indices(n))
        self.summary.frames_sampled += len(sampled)
        ep_stats = ImageStats()
        codec = self.options.video_codec
        kind = fr.cameras[side]
        packets = fr.video.get(side, []) if kind == "video" else []
        lead = next((i for i, p in enumerate(packets) if p.frame is not None), len(packets))
        inner_decode_only = decode_only_inside(packets)
        if kind == "image":
            mode, reason = "encode", "JPEG images in the episode"
        elif codec != "h264":
            mode, reason = "encode", f"--video-codec {codec}"
        elif inner_decode_only:
            mode = "encode"
            reason = "decode-only video messages between episode frames"
        else:
            mode, reason = "passthrough", ""
        decoder = None
        if kind == "video":
            decoder = av.CodecContext.create("h264", "r")
            decoder.thread_count = self.options.threads
            decoder.thread_type = "AUTO"
        if mode == "passthrough":
            size = sum(len(p.data) for p in packets)
            w = self._writer_for(mode, size, first_keyframe=packets[0].data)
        else:
            w = None  # opened at the first frame, when its size is known
        first_slot = None
        pending: list[int | None] = []

        def image(k: int, frame: av.VideoFrame | np.ndarray) -> None:
            nonlocal w, first_slot
            if isinstance(frame, np.ndarray):
                h_, w_ = frame.shape[:2]
            else:
                h_, w_ = frame.height, frame.width
            if k == 0:
                self._check_shape(fr, h_, w_)
            if mode == "encode":
                if w is None:
                    per_frame = (
                        (self.writer.bytes / max(self.writer.frames_encoded, 1))
                        if (self.writer is not None and self.writer.mode == "encode")
                        else 0
                    )
                    w = self._writer_for(mode, int(per_frame * n), codec=codec, width=w_, height=h_)
                    first_slot = w.slots
                w.encode(frame, keyframe=k == 0)
            if k in sampled:
                rgb = frame if isinstance(frame, np.ndarray) else frame.to_ndarray(format="rgb24")
                ep_stats.add(rgb)

        def decoded(frames: list[av.VideoFrame]) -> None:
            for frame in frames:
                k = pending.pop(0)
                self.summary.frames_decoded += 1
                if k is not None:
                    image(k, frame)

        if kind == "video":
            assert decoder is not None
            # A copied stream is decoded only as far as the sampled frames need; an encoded one
            # is decoded whole.
            need = (
                needed_for_decoding(packets, sampled)
                if mode == "passthrough"
                else [True] * len(packets)
            )
            for i, p in enumerate(packets):
                if mode == "passthrough":
                    assert w is not None
                    if i == lead:
                        first_slot = w.slots
                    w.write_packet(p.data, p.keyframe)
                    self.summary.packets_copied += 1
                if not need[i]:
                    self.summary.packets_not_decoded += 1
                    continue
                pending.append(p.frame)
                decoded(decoder.decode(av.Packet(p.data)))
            decoded(decoder.decode(None))
        else:
            from schemas.episode_read import iter_camera_frames

            for k, rgb in iter_camera_frames(fr.episode.path, side, fr.t_ns):
                image(k, rgb)
        if first_slot is None or w is None:
            raise ExportInputError(f"{fr.episode.path}: camera {side} has no frame")
        if mode == "encode":
            self.summary.frames_encoded += n
        self._count(mode, reason)
        self.stats.merge(ep_stats)
        row = {
            f"videos/{self.key}/chunk_index": self.chunk,
            f"videos/{self.key}/file_index": self.file,
            f"videos/{self.key}/from_timestamp": first_slot / self.options.fps,
            f"videos/{self.key}/to_timestamp": (first_slot + n) / self.options.fps,
            f"umi/{self.key}/passthrough": mode == "passthrough",
        }
        return row, ep_stats

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _tasks_table(tasks: dict[str, int]) -> pa.Table:
    """``meta/tasks.parquet``: LeRobot writes a pandas frame indexed by ``task`` with a
    ``task_index`` column; the pandas metadata makes ``pandas.read_parquet`` give it back so."""
    names = sorted(tasks, key=tasks.__getitem__)
    table = pa.table(
        {
            "task_index": pa.array([tasks[t] for t in names], pa.int64()),
            "task": pa.array(names, pa.string()),
        }
    )
    pandas_md = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_md).encode()})


def _stats_columns(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {
        f"stats/{feature}/{name}": np.asarray(value).tolist()
        for feature, s in stats.items()
        for name, value in s.items()
    }


def export_lerobot(
    sources: list[Path],
    out_dir: Path,
    options: LeRobotOptions = LeRobotOptions(),
    progress: Progress | None = None,
) -> ExportSummary:
    """Write the episodes named by ``sources`` as a LeRobot v3.0 dataset at ``out_dir``."""
    t0 = time.perf_counter()
    progress = progress or (lambda *_: None)
    if options.video_codec not in ENCODERS:
        raise ExportInputError(
            f"--video-codec {options.video_codec!r}: expected one of {', '.join(ENCODERS)}"
        )
    if options.fps <= 0:
        raise ExportInputError(f"--fps {options.fps}: must be positive")
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ExportInputError(
            f"{out_dir}: exists and is not an empty folder; choose a new -o/--out or remove it"
        )
    if options.labels_dir is not None and not options.labels_dir.is_dir():
        raise ExportInputError(f"--labels-dir {options.labels_dir}: not a folder")
    summary = ExportSummary(out_dir)
    items, summary.filtered = select(find_episodes(list(sources)), options.where)
    if not items:
        raise ExportInputError(
            "no episode to export"
            + (f": --where filtered out all {len(summary.filtered)}" if summary.filtered else "")
        )
    planned = _plan(items, options)
    with atomic_directory(out_dir) as root:
        _write(root, planned, options, summary, progress)
    summary.wall_s = time.perf_counter() - t0
    return summary


def _write(
    root: Path,
    planned: list[_Planned],
    options: LeRobotOptions,
    summary: ExportSummary,
    progress: Progress,
) -> None:
    fps = options.fps
    tasks: dict[str, int] = {}
    episode_rows: list[dict[str, Any]] = []
    all_stats: dict[str, list[np.ndarray]] = {}
    videos: dict[str, _Videos] = {}
    arms: tuple[str, ...] | None = None
    cameras: tuple[str, ...] | None = None
    first_episode: Path | None = None
    data_tables: list[pa.Table] = []
    data_bytes = 0
    data_chunk, data_file, data_files = 0, 0, 0
    index = 0

    def flush_data() -> None:
        nonlocal data_tables, data_bytes, data_files
        if not data_tables:
            return
        path = root / DATA_PATH.format(chunk_index=data_chunk, file_index=data_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(data_tables), path)
        data_tables, data_bytes = [], 0
        data_files += 1

    progress("episodes", 0, len(planned))
    for e, plan in enumerate(planned):
        fr = read_frames(plan.item.path, plan.labels, require_labels=options.require_labels)
        if plan.labels is None:
            summary.unlabelled.append(fr.episode.episode_id)
        ep_cameras = tuple(s for s in CAMERA_ORDER if s in fr.cameras)
        if arms is None:
            arms, cameras, first_episode = fr.arms, ep_cameras, fr.episode.path
            videos = {s: _Videos(root, video_key(s), options, summary) for s in cameras}
        elif fr.arms != arms or ep_cameras != cameras:
            raise ExportInputError(
                f"{fr.episode.path}: arms {list(fr.arms)} and cameras {list(ep_cameras)}, but "
                f"{first_episode} has arms {list(arms)} and cameras {list(cameras or ())}: one "
                "dataset has one state layout and one set of video features"
            )
        summary.time_gaps += _check_fps(fr, fps)
        n = fr.n_frames
        state = _state(fr)
        action = np.concatenate([state[1:], state[-1:]], axis=0)  # next frame's state; last holds
        task_idx = np.array([tasks.setdefault(t, len(tasks)) for t in fr.tasks], dtype=np.int64)
        frame_index = np.arange(n, dtype=np.int64)
        timestamp = (frame_index / fps).astype(np.float32)
        valid = np.stack([fr.valid[a] for a in arms], axis=1)
        columns = {
            "observation.state": state,
            "action": action,
            "timestamp": timestamp,
            "frame_index": frame_index,
            "episode_index": np.full(n, e, dtype=np.int64),
            "index": np.arange(index, index + n, dtype=np.int64),
            "task_index": task_idx,
            "exposure_time_ns": fr.t_ns.astype(np.int64),
            "frame_valid": valid,
        }
        table = pa.table(
            {
                "observation.state": _fixed_list(state, pa.float32()),
                "action": _fixed_list(action, pa.float32()),
                "frame_valid": _fixed_list(valid, pa.bool_()),
                "exposure_time_ns": pa.array(columns["exposure_time_ns"]),
                "timestamp": pa.array(timestamp),
                "frame_index": pa.array(frame_index),
                "episode_index": pa.array(columns["episode_index"]),
                "index": pa.array(columns["index"]),
                "task_index": pa.array(task_idx),
            }
        )
        if data_tables and (data_bytes + table.nbytes) >= options.data_files_size_in_mb * 1e6:
            flush_data()
            data_chunk, data_file = _next_file(data_chunk, data_file, options.chunks_size)
        data_tables.append(table)
        data_bytes += table.nbytes
        ep_stats: dict[str, dict[str, np.ndarray]] = {}
        for name, values in columns.items():
            ep_stats[name] = vector_stats(values)
            all_stats.setdefault(name, []).append(np.asarray(values))
        row: dict[str, Any] = {
            "episode_index": e,
            "tasks": list(dict.fromkeys(fr.tasks)),
            "length": n,
            "data/chunk_index": data_chunk,
            "data/file_index": data_file,
            "dataset_from_index": index,
            "dataset_to_index": index + n,
        }
        for side, vw in videos.items():
            vrow, img_stats = vw.add_episode(fr, side)
            row.update(vrow)
            ep_stats[vw.key] = img_stats.stats()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row["umi/episode_id"] = fr.episode.episode_id
        row["umi/session_id"] = fr.episode.session_id
        row.update(_stats_columns(ep_stats))
        episode_rows.append(row)
        index += n
        progress("episodes", e + 1, len(planned))
    flush_data()
    for vw in videos.values():
        vw.close()
    assert arms is not None and cameras is not None

    # meta/episodes, meta/tasks, meta/stats, meta/info
    ep_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), ep_path)
    pq.write_table(_tasks_table(tasks), root / "meta" / "tasks.parquet")
    stats: dict[str, Any] = {
        name: to_json(vector_stats(np.concatenate(parts))) for name, parts in all_stats.items()
    }
    for vw in videos.values():
        stats[vw.key] = to_json(vw.stats.stats())
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    names = state_names(arms)
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": [len(names)], "names": names},
        "action": {"dtype": "float32", "shape": [len(names)], "names": names},
    }
    for vw in videos.values():
        assert vw.shape is not None and vw.first_path is not None
        features[vw.key] = {
            "dtype": "video",
            "shape": [vw.shape[0], vw.shape[1], 3],
            "names": ["height", "width", "channels"],
            "info": video_info(vw.first_path),
        }
    features["frame_valid"] = {"dtype": "bool", "shape": [len(arms)], "names": list(arms)}
    features["exposure_time_ns"] = {"dtype": "int64", "shape": [1], "names": None}
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "umi_bimanual" if len(arms) == 2 else "umi_single_arm",
        "total_episodes": len(episode_rows),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": options.chunks_size,
        "data_files_size_in_mb": _mb(options.data_files_size_in_mb),
        "video_files_size_in_mb": _mb(options.video_files_size_in_mb),
        "fps": fps,
        "splits": {"train": f"0:{len(episode_rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    summary.episodes, summary.frames, summary.tasks = len(episode_rows), index, len(tasks)
    summary.files = {"data": data_files, **{vw.key: vw.files for vw in videos.values()}}


def _mb(value: float) -> int | float:
    return int(value) if float(value).is_integer() else float(value)

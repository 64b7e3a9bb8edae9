"""Ingest one raw session: its frames, clocks, poses and widths, cut into episode MCAPs.

The story, top to bottom: read and validate the inputs; decode each camera once (tags, image
statistics, clock offset); keep the frames with a trustworthy time and pair the two cameras; find
the world from the static reference; fuse each gripper tracker at the frame times; measure widths;
cut episodes; write each one; account for every frame.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas import mcap_format as M
from schemas import qc as Q
from schemas.catalog import EpisodeRow
from schemas.privacy import pseudonym
from schemas.raw_logs import read_encoder_csv
from schemas.versioning import software_version
from umi_ingest.camera.one_pass import CameraAnalysis, analyse_camera
from umi_ingest.episodes import plan_episodes
from umi_ingest.frames import UsableFrames, pair_frames, usable_frames
from umi_ingest.fusion.extrinsics import gripper_poses
from umi_ingest.fusion.fuse import clean_samples, fuse_samples
from umi_ingest.fusion.reference import world_from_reference
from umi_ingest.inputs import OutputError, SessionInputs
from umi_ingest.output.episode import (
    ArmTrack,
    CameraStream,
    EpisodeContent,
    FusionDecisions,
    ImageEncoding,
    write_episode,
)
from umi_ingest.output.qc import episode_qc
from umi_ingest.width.measure import widths_from_distances, widths_from_encoder


@dataclass(frozen=True)
class IngestOptions:
    image_codec: str = "video"  # "video" (H.264 passed through) or "jpeg"
    offset_ms: float | None = None  # overrides the estimated and calibrated clock offsets
    jpeg_quality: int = 90
    max_pose_gap_s: float = 0.1
    max_width_gap_s: float = 0.2
    min_episode_frames: int = 24
    # HMAC key for collector pseudonyms (schemas/privacy.py); None withholds raw collector ids.
    pseudonym_secret: str | None = field(default=None, repr=False)

    def key(self) -> str:
        values = asdict(self)
        # What the secret does (its pseudonyms) decides the output, never the secret itself.
        if self.pseudonym_secret:
            values["pseudonym_secret"] = pseudonym("umi-ingest-options", self.pseudonym_secret)
        return json.dumps(values, sort_keys=True)


@dataclass(frozen=True)
class SessionResult:
    """One ingested session, assembled once when it is done: its episodes' catalog rows and its
    frame account (every frame in is written or dropped for a reason), checked on creation."""

    session_id: str
    episodes: tuple[EpisodeRow, ...]
    frames_in: int
    frames_written: int
    drops: Mapping[str, int]  # reason -> frames
    notes: tuple[str, ...]
    clock: Mapping[str, dict[str, Any]]  # camera name -> its clock (ClockResult.to_dict)
    fusion: Mapping[str, Any]  # tracker role -> its fusion report

    def __post_init__(self) -> None:
        dropped = sum(self.drops.values())
        if self.frames_in != self.frames_written + dropped:
            raise ValueError(
                f"session {self.session_id}: frame account does not balance: {self.frames_in} in, "
                f"{self.frames_written} written + {dropped} dropped"
            )

    @property
    def raw_used_fraction(self) -> float:
        return self.frames_written / self.frames_in if self.frames_in else 0.0


def _events(inputs: SessionInputs) -> list[tuple[int, str]]:
    if inputs.events is None:
        return []
    return [
        (int(t), str(e))
        for t, e in zip(inputs.events.host_time_ns, inputs.events.event, strict=True)
    ]


def _world(inputs: SessionInputs):
    """``(WorldFrame or None, its report)`` from the static reference, when there is one."""
    if "static_reference" not in inputs.logs:
        return None, None
    t, T, trusted, _ = clean_samples(inputs.logs["static_reference"])
    return world_from_reference((t, T, trusted))


def _tracker_samples(inputs: SessionInputs, side: str, world, options):
    """One gripper tracker's log cleaned, moved into the world and fused (no frame times yet)."""
    t, T, trusted, clean = clean_samples(inputs.logs[f"{side}_gripper"])
    if world is not None:
        T = world.to_world(t, T)
    fused = fuse_samples(t, T, trusted, max_gap_s=options.max_pose_gap_s)
    return t, T, trusted, clean, fused, world


def _trackers(inputs: SessionInputs, options):
    world, ref_report = _world(inputs)
    return world, ref_report, {s: _tracker_samples(inputs, s, world, options) for s in inputs.sides}


def _arm(inputs, side, grid_t, samples, analysis, video_index, options) -> tuple[ArmTrack, dict]:
    role = f"{side}_gripper"
    t, T_samples, trusted, clean, fused_samples, world = samples
    fused = fused_samples.at(grid_t)
    decisions = FusionDecisions(
        t_ns=t,
        reason=fused.reason,
        T_world_tracker=T_samples,
        T_universe_world=world.at(grid_t)
        if world is not None
        else np.tile(np.eye(4), (len(grid_t), 1, 1)),
        unsupported=fused.unsupported,
    )
    ext = inputs.trackers[role]["extrinsics"]
    T_tracker_tcp = np.asarray(ext["T_tracker_tcp"], dtype=np.float64)
    T_tracker_camera = np.asarray(ext["T_tracker_camera"], dtype=np.float64)
    poses = gripper_poses(fused, T_tracker_tcp, T_tracker_camera)
    grip = inputs.grippers.get(side, {})
    if grip.get("width_source") == "encoder":
        log = read_encoder_csv(inputs.root / grip["encoder_log"])
        widths = widths_from_encoder(
            log, grid_t, options.max_width_gap_s, grip.get("width_range_m")
        )
        source = "encoder"
    else:
        distances = analysis.tag_distance_m[video_index]
        widths = widths_from_distances(
            grid_t,
            distances,
            grip.get("width_calibration"),
            grip.get("width_range_m", (0.0, 0.088)),
            options.max_width_gap_s,
        )
        source = "finger_tags"
    rejected_t = t[fused.rejected & trusted]
    report = {
        "clean": clean.as_dict(),
        "fusion": fused.report.as_dict(),
        "width_detection_rate": widths.detection_rate,
        "width_warnings": widths.warnings,
    }
    return (
        ArmTrack(
            T_world_tracker=fused.T,
            T_world_tcp=poses.T_world_tcp,
            T_world_camera=poses.T_world_camera,
            pose_valid=poses.valid,
            pose_gap_ms=poses.gap_ms,
            pos_cov=poses.tcp_pos_cov,
            rot_cov=poses.rot_cov,
            width_m=widths.width_m,
            width_valid=widths.valid,
            width_gap_ms=widths.gap_ms,
            width_source=source,
            rejected_before=np.searchsorted(rejected_t, grid_t, side="right"),
            T_tracker_tcp=T_tracker_tcp,
            T_tracker_camera=T_tracker_camera,
            decisions=decisions,
        ),
        report,
    )


def ingest_session(
    inputs: SessionInputs, out_dir: Path, options: IngestOptions, input_hash: str, progress=None
) -> SessionResult:
    # Built up while the session runs; the SessionResult is assembled from them at the end.
    notes = [str(p) for p in inputs.notes]
    clocks: dict[str, dict[str, Any]] = {}
    fusion: dict[str, Any] = {}
    sides = inputs.sides
    analysis: dict[str, CameraAnalysis] = {}
    usable: dict[str, UsableFrames] = {}
    # One thread per camera: decoding and OpenCV release the GIL, so the two passes overlap.
    # The trackers' fusion needs no frame times until its last step: it runs beside them, in
    # the time the decoders leave a core idle, instead of after them.
    with ThreadPoolExecutor(len(sides) + 1) as pool:
        passes = {
            s: pool.submit(analyse_camera, inputs, s, options.offset_ms, progress) for s in sides
        }
        trackers = pool.submit(_trackers, inputs, options)
        analysed = {s: f.result() for s, f in passes.items()}
        world, ref_report, samples = trackers.result()
    for side in sides:
        a = analysed[side]
        analysis[side] = a
        if a.decode_error:
            notes.append(f"{inputs.cameras[side]['video_file']}: {a.decode_error}")
        usable[side] = usable_frames(inputs.timestamps[side], a.clock, a.n_video)
        clocks[inputs.cameras[side]["name"]] = a.clock.to_dict()

    # The frame grid: the primary camera's usable frames that have a partner in the other camera.
    primary = sides[0]
    grid = usable[primary]
    partner = {primary: np.arange(len(grid))}
    keep = np.ones(len(grid), dtype=bool)
    fate = {s: np.full(len(usable[s]), "", dtype=object) for s in sides}
    for side in sides[1:]:
        period_ns = int(1e9 / float(inputs.cameras[side].get("fps_nominal", 30.0)))
        p = pair_frames(grid.t_ns, usable[side].t_ns, period_ns // 2)
        keep &= p >= 0
        partner[side] = p
    fate[primary][~keep] = "no_frame_from_other_camera"
    grid_rows = np.flatnonzero(keep)
    grid_t = grid.t_ns[grid_rows]

    if "static_reference" in inputs.logs:
        fusion["static_reference"] = ref_report.as_dict() if ref_report else None
        if world is None:
            notes.append("static reference never trusted: world = OpenVR universe")
        elif world.shifted:
            notes.append(f"tracking universe shifted {len(world.pieces) - 1} time(s)")

    arms: dict[str, ArmTrack] = {}
    video_index = {}
    for side in sides:
        rows = partner[side][grid_rows]
        video_index[side] = usable[side].video_index[rows]
        arms[side], fusion[f"{side}_gripper"] = _arm(
            inputs, side, grid_t, samples[side], analysis[side], video_index[side], options
        )
    valid = np.logical_and.reduce([a.pose_valid & a.width_valid for a in arms.values()])
    plan = plan_episodes(grid_t, valid, _events(inputs), options.min_episode_frames)
    notes += plan.notes
    fate[primary][grid_rows] = plan.fate
    for side in sides[1:]:
        paired = partner[side][grid_rows]
        fate[side][:] = "no_frame_from_other_camera"
        fate[side][paired] = plan.fate

    cameras = [
        CameraStream(
            side=s,
            video_path=inputs.root / inputs.cameras[s]["video_file"],
            video_index=video_index[s],
            t_of_video=dict(
                zip(usable[s].video_index.tolist(), usable[s].t_ns.tolist(), strict=True)
            ),
        )
        for s in sides
    ]
    ctx = _EpisodeContext(
        inputs, out_dir, options, input_hash, grid_t, cameras, arms, analysis, video_index
    )
    episode_rows: list[EpisodeRow] = []
    for ep in plan.episodes:
        episode_rows.append(_write(ctx, ep))
        if progress:
            progress("episodes", ep.index + 1, len(plan.episodes))

    drops: Counter[str] = Counter()
    for side in sides:
        drops.update(usable[side].drops)
        drops.update(fate[side][fate[side] != ""].tolist())
    return SessionResult(
        session_id=inputs.session_id,
        episodes=tuple(episode_rows),
        frames_in=sum(usable[s].frames_in for s in sides),
        frames_written=sum(int(np.sum(fate[s] == "")) for s in sides),
        drops=dict(drops),
        notes=tuple(notes),
        clock=clocks,
        fusion=fusion,
    )


@dataclass
class _EpisodeContext:
    """What writing any episode of the session needs: the session's frame grid and its tracks."""

    inputs: SessionInputs
    out_dir: Path
    options: IngestOptions
    input_hash: str
    grid_t: np.ndarray
    cameras: list[CameraStream]
    arms: dict[str, ArmTrack]
    analysis: dict[str, CameraAnalysis]
    video_index: dict[str, np.ndarray]


def _write(ctx: _EpisodeContext, ep) -> EpisodeRow:
    inputs, out_dir, options, input_hash = ctx.inputs, ctx.out_dir, ctx.options, ctx.input_hash
    grid_t, cameras, arms = ctx.grid_t, ctx.cameras, ctx.arms
    analysis, video_index = ctx.analysis, ctx.video_index
    sl = slice(ep.start, ep.stop)
    episode_id = M.episode_id(inputs.session_id, ep.index)
    path = Path(out_dir) / f"{episode_id}.mcap"
    primary = cameras[0].side
    stats = {k: v[video_index[primary][sl]] for k, v in analysis[primary].stats.items()}
    clock = analysis[primary].clock
    qc = episode_qc(
        {
            s: {
                "T_world_tcp": a.T_world_tcp[sl],
                "pose_valid": a.pose_valid[sl],
                "pose_gap_ms": a.pose_gap_ms[sl],
                "width_valid": a.width_valid[sl],
                "tag_measured": np.isfinite(analysis[s].tag_distance_m[video_index[s][sl]]),
                "rejected": int(a.rejected_before[ep.stop - 1] - a.rejected_before[ep.start]),
            }
            for s, a in arms.items()
        },
        stats,
        arms[primary].T_world_camera[sl],
        clock.confidence,
        fps=Q.frame_rate_hz(grid_t[sl]),
    )
    clock_meta = {}
    for s in arms:
        c = analysis[s].clock
        name = inputs.cameras[s]["name"]
        clock_meta.update(
            {
                f"{name}.offset_ns": c.offset_ns,
                f"{name}.confidence": c.confidence,
                f"{name}.drift_ppm": c.clock.drift_ppm,
                f"{name}.source": c.source,
                f"{name}.method": c.estimate.method if c.estimate else c.source,
                f"{name}.offset_std_ns": c.estimate.stderr_ns if c.estimate else 0,
            }
        )
    lost = 0
    for s in arms:
        ts = inputs.timestamps[s]
        counter_of = np.full(int(ts.frame_index.max()) + 1, -1, dtype=np.int64)
        counter_of[ts.frame_index] = ts.frame_counter
        frames = video_index[s][sl]
        # Counter steps beyond the frames' own steps: a frame dropped here for another reason
        # (a bad stamp) is no frame lost on the rig.
        gaps = np.diff(counter_of[np.minimum(frames, len(counter_of) - 1)]) - np.diff(frames)
        lost += int(np.sum(gaps[gaps > 0]))
    metadata = {
        M.META_CLOCK: clock_meta,
        M.META_QC: {
            "flags": qc["qc_flags"],
            **{k: v for k, v in qc.items() if k != "qc_flags"},
            "raw_used_fraction": len(grid_t[sl]) / max(len(grid_t), 1),
        },
        M.META_SESSION: {
            "input_hash": input_hash,
            **{
                f"source_frames.{inputs.cameras[s]['name']}": [
                    int(video_index[s][ep.start]),
                    int(video_index[s][ep.stop - 1]),
                ]
                for s in arms
            },
        },
    }
    t0 = int(grid_t[ep.start])
    logs = [(t0, "info", f"episode {episode_id}: frames {ep.start}..{ep.stop - 1} of the session")]
    if qc["qc_flags"]:
        logs.append((t0, "warning", "QC flags: " + ", ".join(qc["qc_flags"])))
    content = EpisodeContent(
        episode_id, ep.index, grid_t, ep.start, ep.stop, cameras, arms, metadata, logs
    )
    try:
        write_episode(
            path,
            content,
            session_doc=inputs.doc,
            session_json=inputs.session_json,
            encoding=ImageEncoding(options.image_codec, options.jpeg_quality),
        )
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the episode: {exc}") from exc
    return _catalog_row(ctx, path, content, qc, lost, clock)


def _catalog_row(
    ctx: _EpisodeContext, path: Path, content: EpisodeContent, qc, lost, clock
) -> EpisodeRow:
    inputs, grid_t = ctx.inputs, content.grid_t
    start, last = content.start, content.stop - 1
    task = inputs.doc["task"]
    return EpisodeRow(
        episode_id=content.episode_id,
        session_id=inputs.session_id,
        path=path.name,
        episode_index=content.episode_index,
        site=inputs.doc.get("site", ""),
        collector_id=inputs.doc.get("collector_id", ""),
        task_id=task["task_id"],
        task_family=task["family"],
        arms=",".join(content.arms),
        frames=content.stop - content.start,
        duration_s=float(grid_t[last] - grid_t[start]) / 1e9,
        t_start_ns=int(grid_t[start]),
        t_end_ns=int(grid_t[last]),
        pose_valid_fraction=qc["pose_valid_fraction"],
        gripper_valid_fraction=qc["gripper_valid_fraction"],
        max_pose_gap_ms=qc["max_pose_gap_ms"],
        rejected_outliers=qc["rejected_outliers"],
        jitter_mm=qc["jitter_mm"],
        tag_detection_rate=qc["tag_detection_rate"],
        blur_score_min=qc["blur_score_min"],
        frozen_frames=qc["frozen_frames"],
        lost_frames=lost,
        clock_offset_ms=clock.offset_ms,
        clock_confidence=clock.confidence,
        qc_flags=tuple(qc["qc_flags"]),
        input_hash=ctx.input_hash,
        # The version the input hash was taken with (umi_ingest.run.ingest_one).
        software_version=software_version(),
    )

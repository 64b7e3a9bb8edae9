"""``umi simulate``: write one raw session in format v1, plus ground truth that no stage may read.

Randomness is split per component (scene, rig, task, each camera, each tracker) from one seed, so
the same seed gives the same bytes, and injecting a fault changes only what the fault touches.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from scipy.spatial.transform import Rotation

from schemas import versioning
from schemas.atomic import atomic_directory
from schemas.errors import UserError
from schemas.intrinsics import Intrinsics
from schemas.poses import invert_T, make_T
from schemas.raw_logs import (
    TrackingResult,
    write_events_csv,
    write_timestamps_csv,
    write_tracker_log,
)
from schemas.session import calibration_hash
from umi_sim.camera import CameraClock, FrameTimes, H264Writer, frame_times
from umi_sim.damage import damage_files
from umi_sim.faults import check_faults
from umi_sim.files import as_list, write_json
from umi_sim.human import make_human_script
from umi_sim.render import FingerGeometry, Scene, default_intrinsics, lens_intrinsics, render_frame
from umi_sim.rig import Rig, make_rig
from umi_sim.task import BRIEFS, WIDTH_RANGE_M, Script, make_script
from umi_sim.trackers import (
    FAULT,
    HUMAN_TRACKER_NOISE,
    TrackerLog,
    TrackerNoise,
    WanderingError,
    poll_times,
    simulate_log,
)
from umi_sim.truth import write_truth

if TYPE_CHECKING:
    from umi_sim.calibration import Calibrate

FPS = 30
TAG_IDS = {"right": (0, 1), "left": (6, 7)}
TAG_SIZE_M = 0.016

Progress = Callable[[str, int, int], None]
_Result = TypeVar("_Result")

# ``clean``: the scripted robot-like operator of before (its output is unchanged); ``human``: the
# operator of umi_sim.human and the sensor flaws of docs/sim_realism.md.
REALISM_LEVELS = ("clean", "human")


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    minutes: float = 2.0
    resolution: tuple[int, int] = (480, 360)
    faults: tuple[str, ...] = ()
    offset_ms: float | None = None  # camera-to-tracker latency; random 20-60 ms when None
    task_id: str | None = None
    realism: str = "clean"

    def __post_init__(self) -> None:
        if self.realism not in REALISM_LEVELS:
            raise UserError(f"realism: {self.realism!r} is not one of {', '.join(REALISM_LEVELS)}")


@dataclass(frozen=True)
class SimResult:
    session_dir: Path
    n_frames: dict[str, int]
    n_dropped: dict[str, int]
    n_tracker_rows: dict[str, int]
    n_episodes: int
    duration_s: float
    task_id: str


def simulate(
    out_dir: Path,
    config: SimConfig,
    progress: Progress | None = None,
    calibrate: Calibrate | None = None,
) -> SimResult:
    """Write a session into ``out_dir`` (created; must not exist or be empty), atomically.

    At ``human``, with ``calibrate``, the extrinsics in session.json are what ``umi calibrate``
    found on a simulated calibration recording of the same rig; without it, the true ones (the
    truth's ``realism.extrinsics`` says which).
    """
    check_faults(config.faults)
    out_dir = Path(out_dir)
    result = build_atomically(
        out_dir,
        lambda tmp: _simulate_into(tmp, config, progress or (lambda *_: None), calibrate),
    )
    return SimResult(**{**result.__dict__, "session_dir": out_dir})


def build_atomically(out_dir: Path, build: Callable[[Path], _Result]) -> _Result:
    """Run ``build`` on a temporary sibling folder, then rename it to ``out_dir`` (which must not
    exist or be empty): a crash leaves no half-written session behind."""
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir}: not empty; choose a new folder or remove it first")
    with atomic_directory(out_dir) as tmp:
        result = build(tmp)
    return result


RNG_NAMES = ("scene", "rig", "task", "right", "left", "trk_r", "trk_l", "trk_ref", "meta")


def session_rngs(seed: int) -> dict[str, np.random.Generator]:
    """One generator per component (``RNG_NAMES``), split from ``seed``.

    Any recording simulated with the same seed gets the same ``make_rig(rngs["rig"])``: the same
    serials and mounts, so a calibration recording and a session share one rig.
    """
    children = np.random.SeedSequence(seed).spawn(len(RNG_NAMES))
    return {n: np.random.default_rng(c) for n, c in zip(RNG_NAMES, children, strict=True)}


# The ``human`` level's own generators, apart from RNG_NAMES so that ``clean`` draws what it always
# drew. A lens belongs to the rig: a session and a calibration recording of one seed share it.
REALISM_RNG_NAMES = (
    "lens_right",
    "lens_left",
    "err_right_gripper",
    "err_left_gripper",
    "err_static_reference",
)


# At ``human`` a lab's few rigs record many sessions: seed s uses rig s % HUMAN_RIGS (mounts,
# serials, lenses, each tracker's noise figures), calibrated once per process (and rig) by
# ``umi calibrate``. At ``clean`` every seed has its own rig, as before.
HUMAN_RIGS = 8


def rig_seed(seed: int, realism: str) -> int:
    return seed % HUMAN_RIGS if realism == "human" else seed


def session_rig(seed: int, realism: str) -> Rig:
    return make_rig(session_rngs(rig_seed(seed, realism))["rig"])


def realism_rng(seed: int, name: str, stream: int = 0) -> np.random.Generator:
    """``stream`` tells apart what one seed draws for different recordings or purposes."""
    return np.random.default_rng([seed, 16, REALISM_RNG_NAMES.index(name), stream])


def camera_intrinsics(cfg: SimConfig) -> dict[str, Intrinsics]:
    """Each camera's intrinsics: the ideal pinhole at ``clean``, a real lens at ``human``."""
    width, height = cfg.resolution
    if cfg.realism != "human":
        pinhole = default_intrinsics(width, height)
        return {"right": pinhole, "left": pinhole}
    return {
        s: lens_intrinsics(width, height, realism_rng(rig_seed(cfg.seed, "human"), f"lens_{s}"))
        for s in ("right", "left")
    }


def lens_record(intrinsics: Intrinsics) -> dict:
    return {"model": intrinsics.distortion_model, "coefficients": list(intrinsics.distortion)}


def session_epoch_ns(seed: int) -> int:
    """Host clock at the start of the session simulated with ``seed``."""
    return (1_765_000_000 + 86_400 * (seed % 3650)) * 1_000_000_000


def _simulate_into(
    root: Path, cfg: SimConfig, progress: Progress, calibrate: Calibrate | None = None
) -> SimResult:
    rng = session_rngs(cfg.seed)
    task_ids = sorted(BRIEFS)
    brief = BRIEFS[cfg.task_id or task_ids[cfg.seed % len(task_ids)]]
    scene = Scene.generate(cfg.seed, list(brief.objects))
    rig = session_rig(cfg.seed, cfg.realism)
    duration_s = cfg.minutes * 60.0
    if cfg.realism == "human":
        script = make_human_script(brief, scene.object_positions, duration_s, rng["task"])
    else:
        script = make_script(brief, scene.object_positions, duration_s, rng["task"])
    truth: dict = {"faults": [], "clock": {}, "roles": {}}
    if "stuck_gripper" in cfg.faults:
        script.right.width_m = [script.right.width_m[0]] * len(script.right.width_m)
        truth["faults"].append(
            {"name": "stuck_gripper", "t_start_s": 0.0, "t_end_s": duration_s, "gripper": "right"}
        )
    epoch_ns = session_epoch_ns(cfg.seed)
    intrinsics = camera_intrinsics(cfg)
    if cfg.realism == "human":
        truth["realism"] = {"cameras": {s: lens_record(k) for s, k in intrinsics.items()}}

    frames: dict[str, FrameTimes] = {}
    for side in ("right", "left"):
        r = rng[side]
        ft = camera_frame_times(side, duration_s, epoch_ns, cfg, r, rng["meta"], truth)
        frames[side] = ft
        write_camera(root, side, ft, script, rig, scene, intrinsics[side], cfg, truth, r, progress)

    tracker_logs = write_trackers(root, script, rig, duration_s, epoch_ns, cfg, truth, rng)
    events = [(epoch_ns + int(t * 1e9), name) for t, name in script.events]
    write_events_csv(root / "events.csv", [e[0] for e in events], [e[1] for e in events])

    doc = _session_json(cfg, brief, rig, intrinsics, epoch_ns)
    write_json(root / "session.json", doc)
    if cfg.realism == "human":
        from umi_sim.calibration import calibrated_extrinsics  # it builds on this module

        truth["realism"]["extrinsics"] = calibrated_extrinsics(root, cfg, rig, calibrate, progress)
        doc = json.loads((root / "session.json").read_text())
    damage_files(root, cfg, doc, rig, truth, rng["meta"])
    write_truth(root / "ground_truth", cfg, script, frames, rig, epoch_ns, truth, tracker_logs)
    return SimResult(
        session_dir=root,
        n_frames={s: len(f.frame_counter) for s, f in frames.items()},
        n_dropped={s: len(f.dropped_counters) for s, f in frames.items()},
        n_tracker_rows={k: len(v.host_time_ns) for k, v in tracker_logs.items()},
        n_episodes=sum(1 for _, e in script.events if e == "STOP"),
        duration_s=duration_s,
        task_id=brief.task_id,
    )


def camera_frame_times(
    side: str,
    duration_s: float,
    epoch_ns: int,
    cfg: SimConfig,
    rng: np.random.Generator,
    meta_rng: np.random.Generator,
    truth: dict,
) -> FrameTimes:
    """One camera's clock and frame times (recorded in ``truth["clock"]``); 20-60 ms latency
    drawn from ``meta_rng`` unless ``cfg.offset_ms``; the left camera's differs by up to 3 ms."""
    latency_ms = cfg.offset_ms if cfg.offset_ms is not None else meta_rng.uniform(20, 60)
    clock = CameraClock(
        latency_ns=int(
            round((latency_ms + (0.0 if side == "right" else rng.uniform(-3, 3))) * 1e6)
        ),
        device_epoch_ns=int(rng.integers(10**12, 10**15)),
        drift_ppm=float(rng.uniform(-40, 40)),
        jitter_ns=800_000.0,
        drop_probability=0.003,
    )
    ft = frame_times(duration_s, FPS, clock, epoch_ns, int(rng.integers(0, 10**6)), rng)
    truth["clock"][f"{side}_camera"] = {
        "offset_ns": clock.latency_ns,
        "offset_ms": clock.latency_ns / 1e6,
        "device_epoch_ns": clock.device_epoch_ns,
        "drift_ppm": clock.drift_ppm,
        "meaning": "t_exposure_host_ns = host_time_ns - offset_ns (mean; transfer jitter on top)",
    }
    return ft


def _fault_span(cfg: SimConfig, name: str, t_mid_s: float, length_s: float, truth: dict, **info):
    """The (start, end) seconds of an injected fault, recorded in the truth; None when not injected."""
    if name not in cfg.faults:
        return None
    span = (t_mid_s - length_s / 2, t_mid_s + length_s / 2)
    truth["faults"].append({"name": name, "t_start_s": span[0], "t_end_s": span[1], **info})
    return span


def write_camera(root, side, ft, script, rig, scene, intrinsics, cfg, truth, rng, progress):
    """Render and encode one camera's video and write its timestamps; poses from ``script``."""
    traj = script.right if side == "right" else script.left
    T_table_tcp, width_m = traj.sample(ft.exposure_s)
    T_world_tcp = rig.T_world_table @ T_table_tcp
    T_world_camera = T_world_tcp @ rig.T_tcp_camera[side]
    T_table_camera = invert_T(rig.T_world_table) @ T_world_camera
    spans = {}
    if side == "right":
        # Each at its own time, so that one session can carry all of them.
        for name, at, length in (
            ("frozen_frames", 0.3, 1.5),
            ("motion_blur", 0.42, 2.0),
            ("overexposure", 0.54, 2.0),
            ("underexposure", 0.66, 2.0),
            ("tag_occlusion", 0.78, 2.0),
        ):
            span = _fault_span(
                cfg, name, at * script.duration_s, length, truth, camera="right_camera"
            )
            if span:
                idx = np.flatnonzero((ft.exposure_s >= span[0]) & (ft.exposure_s < span[1]))
                truth["faults"][-1]["frames"] = [int(idx[0]), int(idx[-1]) + 1]
                spans[name] = (int(idx[0]), int(idx[-1]) + 1)
    tags_visible = np.ones(len(ft.exposure_s), dtype=bool)

    def inside(name, i):
        return name in spans and spans[name][0] <= i < spans[name][1]

    n = len(ft.exposure_s)
    frozen = None
    with H264Writer(root / f"{side}_camera.mp4", intrinsics.width, intrinsics.height, FPS) as video:
        for i in range(n):
            gain = 2.6 if inside("overexposure", i) else 0.25 if inside("underexposure", i) else 1.0
            blur = 25.0 if inside("motion_blur", i) else float(rng.uniform(0.0, 1.5))
            tags = TAG_IDS[side]
            if inside("tag_occlusion", i):
                tags = (tags[0], None)  # a thumb or a cloth over one finger
                tags_visible[i] = False
            image = render_frame(
                scene,
                intrinsics,
                T_table_camera[i],
                float(width_m[i]),
                tags,
                gain=gain,
                blur_px=blur,
                rng=rng,
            )
            if inside("frozen_frames", i):
                frozen = image if frozen is None else frozen
                image = frozen
            if inside("motion_blur", i):
                tags_visible[i] = False  # in view, but smeared past what a detector can read
            video.write(image)
            if i % 30 == 0 or i == n - 1:
                progress(f"{side} camera", i + 1, n)
    write_timestamps_csv(
        root / f"{side}_camera_timestamps.csv", ft.frame_counter, ft.device_time_ns, ft.host_time_ns
    )
    truth[f"_frames_{side}"] = {
        "T_world_tcp": T_world_tcp,
        "T_world_camera": T_world_camera,
        "width_m": width_m,
        "tags_visible": tags_visible,
    }


def write_trackers(
    root, script: Script, rig: Rig, duration_s, host_epoch_ns, cfg, truth, rng, error_stream=0
):
    """Write the three tracker logs (grippers from ``script``, the static reference); return them.

    At ``human`` each carries a :class:`WanderingError` of its device (``error_stream`` tells
    recordings of one seed apart)."""
    (root / "trackers").mkdir()
    human = cfg.realism == "human"
    noise = HUMAN_TRACKER_NOISE if human else TrackerNoise()
    logs: dict[str, TrackerLog] = {}
    shift_span = _fault_span(cfg, "universe_shift", script.duration_s * 0.5, 0.0, truth)
    T_shift = make_T(Rotation.from_rotvec([0, 0.05, 0]).as_matrix(), [0.12, 0.0, -0.08])
    for role, key in (
        ("right_gripper", "trk_r"),
        ("left_gripper", "trk_l"),
        ("static_reference", "trk_ref"),
    ):
        r = rng[key]
        t = poll_times(duration_s, noise, r)
        if role == "static_reference":
            true_T = np.broadcast_to(rig.T_universe_world, (len(t), 4, 4)).copy()
        else:
            side = role.split("_")[0]
            T_table_tcp, _ = (script.right if side == "right" else script.left).sample(t)
            true_T = (
                rig.T_universe_world @ rig.T_world_table @ T_table_tcp @ rig.T_tcp_tracker[side]
            )
        error = None
        if human:
            # The device's figures are the rig's; the noise itself is this recording's.
            name = f"err_{role}"
            wander = WanderingError.draw(realism_rng(rig_seed(cfg.seed, "human"), name))
            error = wander.sample(t, realism_rng(cfg.seed, name, 1 + error_stream))
            truth.setdefault("realism", {}).setdefault("trackers", {})[
                rig.tracker_serials[role]
            ] = {"role": role, **wander.__dict__}
        log = simulate_log(t, true_T, host_epoch_ns, noise, r, error=error)
        if shift_span:
            after = log.true_time_s >= shift_span[0]
            log.T_universe_tracker[after] = T_shift @ log.T_universe_tracker[after]
            log.true_T_universe_tracker[after] = T_shift @ log.true_T_universe_tracker[after]
        _tracker_faults(role, log, script.duration_s, cfg, truth)
        serial = rig.tracker_serials[role]
        fmt = ("pos_quat", "wxyz") if role == "static_reference" else ("openvr_3x4", "xyzw")
        write_tracker_log(
            root / "trackers" / f"{serial}.csv",
            log.host_time_ns,
            log.T_universe_tracker,
            log.pose_valid,
            log.connected,
            log.tracking_result,
            pose_format=fmt[0],
            quat_order=fmt[1],
        )
        truth["roles"][serial] = role
        logs[serial] = log
    return logs


def _tracker_faults(
    role: str, log: TrackerLog, duration_s: float, cfg: SimConfig, truth: dict
) -> None:
    t = log.true_time_s
    if role == "right_gripper":
        span = _fault_span(cfg, "long_tracking_loss", duration_s * 0.4, 3.0, truth, tracker=role)
        if span:
            lost = (t >= span[0]) & (t < span[1])
            log.tracking_result[lost] = TrackingResult.Calibrating_OutOfRange
            log.pose_valid[lost] = False
            log.kind[lost] = FAULT
        if "tracker_unplugged" in cfg.faults:
            t0 = duration_s * 0.6
            truth["faults"].append(
                {
                    "name": "tracker_unplugged",
                    "t_start_s": t0,
                    "t_end_s": duration_s,
                    "tracker": role,
                }
            )
            gone = t >= t0
            log.connected[gone] = False
            log.pose_valid[gone] = False
            log.tracking_result[gone] = TrackingResult.Uninitialized
            log.kind[gone] = FAULT
            # OpenVR reports a disconnected device for a moment, then the poller stops listing it.
            keep = t < t0 + 0.5
            for name in (
                "host_time_ns",
                "T_universe_tracker",
                "pose_valid",
                "connected",
                "tracking_result",
                "true_T_universe_tracker",
                "true_time_s",
                "kind",
            ):
                setattr(log, name, getattr(log, name)[keep])
    if role == "left_gripper" and "tracker_never_valid" in cfg.faults:
        truth["faults"].append(
            {
                "name": "tracker_never_valid",
                "t_start_s": 0.0,
                "t_end_s": duration_s,
                "tracker": role,
            }
        )
        log.pose_valid[:] = False
        log.tracking_result[:] = TrackingResult.Uninitialized
        log.kind[:] = FAULT


def camera_entry(side: str, rig: Rig, intrinsics: Intrinsics) -> dict:
    """The session.json ``cameras[]`` entry of one simulated wrist camera."""
    return {
        "name": f"{side}_camera",
        "serial": rig.camera_serials[side],
        "side": side,
        "model": "Hikrobot MV-CS016-10UC (simulated)",
        "fps_nominal": float(FPS),
        "exposure_s": 0.02,
        "intrinsics": intrinsics.to_json(),
        "video_file": f"{side}_camera.mp4",
        "timestamps_file": f"{side}_camera_timestamps.csv",
    }


def tracker_entries(rig: Rig, with_extrinsics: bool = True) -> list[dict]:
    """The session.json ``trackers[]``: right and left gripper, then the static reference.

    ``with_extrinsics`` gives the gripper trackers their true extrinsics (what a calibration
    found); a calibration recording has none yet.
    """
    trackers = []
    for side in ("right", "left"):
        role = f"{side}_gripper"
        entry: dict[str, object] = {
            "serial": rig.tracker_serials[role],
            "role": role,
            "pose_log": f"trackers/{rig.tracker_serials[role]}.csv",
            "pose_format": "openvr_3x4",
        }
        if with_extrinsics:
            # Hash the matrices as written: rounding to 12 places and then to the hash's 9 can
            # differ from rounding to 9 places once (a ...5 at the 10th place).
            T_tracker_tcp = as_list(rig.T_tracker_tcp(side))
            T_tracker_camera = as_list(rig.T_tracker_camera(side))
            entry["extrinsics"] = {
                "T_tracker_tcp": T_tracker_tcp,
                "T_tracker_camera": T_tracker_camera,
                "calibration_hash": calibration_hash(T_tracker_tcp, T_tracker_camera),
                "residual_mm": 0.8,
                "residual_deg": 0.3,
            }
        trackers.append(entry)
    ref = rig.tracker_serials["static_reference"]
    trackers.append(
        {
            "serial": ref,
            "role": "static_reference",
            "pose_log": f"trackers/{ref}.csv",
            "pose_format": "pos_quat",
        }
    )
    return trackers


def gripper_entry(side: str) -> dict:
    """The session.json ``grippers[]`` entry of one simulated gripper (finger tags)."""
    offset = 2 * _finger_offset_m()
    return {
        "side": side,
        "width_source": "finger_tags",
        "tag_ids": list(TAG_IDS[side]),
        "tag_size_m": TAG_SIZE_M,
        "width_range_m": list(WIDTH_RANGE_M),
        "width_calibration": {
            "tag_distance_at_min_m": WIDTH_RANGE_M[0] + offset,
            "tag_distance_at_max_m": WIDTH_RANGE_M[1] + offset,
            "width_min_m": WIDTH_RANGE_M[0],
            "width_max_m": WIDTH_RANGE_M[1],
        },
    }


def identity_fields(seed: int, epoch_ns: int) -> dict:
    """``schema_version``, ``session_id``, ``site``, ``collector_id``, ``recorded_at_utc``."""
    import datetime as _dt

    recorded = _dt.datetime.fromtimestamp(epoch_ns // 10**9, tz=_dt.UTC)
    return {
        "schema_version": versioning.SESSION,
        "session_id": f"sim-{seed:06d}",
        "site": f"sim-home-{seed % 97:04d}",
        "collector_id": f"collector-{(seed * 7919) % 10007:05d}",
        "recorded_at_utc": recorded.strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def _session_json(
    cfg: SimConfig, brief, rig: Rig, intrinsics: dict[str, Intrinsics], epoch_ns: int
) -> dict:
    return {
        **identity_fields(cfg.seed, epoch_ns),
        "task": {
            "task_id": brief.task_id,
            "brief": brief.brief,
            "family": brief.family,
            "objects": list(brief.objects),
        },
        "cameras": [camera_entry(side, rig, intrinsics[side]) for side in ("right", "left")],
        "trackers": tracker_entries(rig),
        "grippers": [gripper_entry(side) for side in ("right", "left")],
        "events_file": "events.csv",
    }


def _finger_offset_m() -> float:
    """Half the tag-centre distance at zero width, from the renderer's finger geometry."""
    centres = FingerGeometry().tag_centres_camera(0.0)
    return float(np.linalg.norm(centres[1] - centres[0]) / 2)

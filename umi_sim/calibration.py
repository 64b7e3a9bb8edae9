"""``umi simulate --calibration``: a raw session (format v1, ``purpose: calibration``) from which
``umi calibrate`` recovers each gripper's tracker-to-camera and tracker-to-TCP extrinsics.

What the simulated operator does (the protocol a real one follows):

- a ChArUco board (:mod:`schemas.charuco`) lies on the table; a divot (a small cone the closed
  fingertips sit in) is fixed on each side of it;
- phase 1: the right gripper looks at the board from ``n_poses`` varied poses, stop and go: each
  held still for about 0.7 s, minimum-jerk moves between. Meanwhile the left gripper, closed, sits
  in the left divot and is pivoted about its fingertips through ``n_pivots`` orientations, each
  held still likewise, tilted away from the board. Phase 2 swaps the hands. Each gripper's
  calibration uses only its own still windows, so the hands need not keep time, and the unknown
  camera-to-tracker latency does not matter;
- board views: camera 24 to 34 cm from the board, up to 40 degrees off its normal, rolled up to
  35 degrees about its optical axis; pivots: tool tilted 10 to 35 degrees from vertical, rolled up
  to 40 degrees. Orientations differ about every axis, which hand-eye calibration needs.

Frames and units as :mod:`umi_sim.rig` (metres, radians, ``T_parent_child``). The rig is
``make_rig`` of the same seed's generators as :func:`umi_sim.session.simulate`: a calibration
recording and a session simulated with one seed share trackers, cameras and mounts.

At realism ``human`` (:func:`calibrated_extrinsics`) a session's extrinsics are what ``umi
calibrate`` (handed in by ``umi/``: the simulator imports no other stage) finds on a recording of
its rig; at ``human`` a rig serves several seeds (``umi_sim.session.HUMAN_RIGS``).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.charuco import DEFAULT_BOARD, CharucoSpec
from schemas.poses import invert_T, make_T
from umi_sim.files import as_list, write_json
from umi_sim.motion import Trajectory
from umi_sim.rig import Rig
from umi_sim.scene import Scene
from umi_sim.session import (
    Progress,
    SimConfig,
    build_atomically,
    camera_entry,
    camera_frame_times,
    camera_intrinsics,
    gripper_entry,
    identity_fields,
    lens_record,
    rig_seed,
    session_epoch_ns,
    session_rig,
    session_rngs,
    tracker_entries,
    write_camera,
    write_trackers,
)
from umi_sim.task import WIDTH_OPEN_M, Script, approach_rotation
from umi_sim.truth import write_truth

__all__ = [
    "simulate_calibration",
    "calibrated_extrinsics",
    "Calibrate",
    "CalibrationReport",
    "BOARD_CENTRE_TABLE_M",
    "DIVOTS_TABLE_M",
]

BOARD_CENTRE_TABLE_M = (0.0, 0.08)
# Fingertips in a divot: the TCP sits 2 mm above the table top.
DIVOTS_TABLE_M = {"right": np.array([0.38, -0.12, 0.002]), "left": np.array([-0.38, -0.12, 0.002])}
_DIVOT_PLAY_M = 0.0001  # a ball tip seats in a cone to about 0.1 mm
CALIBRATION_BRIEF = (
    "CAL Extrinsics calibration: hold each gripper still at varied poses looking at the ChArUco "
    "board, then pivot its closed fingertips in the divot."
)


@dataclass
class _PinnedTrajectory(Trajectory):
    """A trajectory whose TCP position is held at a point over some spans: a fingertip in a divot,
    where the hand's sway turns into rotation about the tip rather than motion of it."""

    pins: list[tuple[float, float, np.ndarray]] = field(default_factory=list)

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T, width = super().sample(t_s)
        t = np.asarray(t_s, dtype=np.float64)
        for t0, t1, point in self.pins:  # later pins refine earlier ones
            T[(t >= t0) & (t <= t1), :3, 3] = point
        return T, width


@dataclass
class _Hold:
    side: str
    kind: str  # "board" or "pivot"
    t_start_s: float
    t_end_s: float


class _Operator:
    """Waypoints of one hand: board views and pivots, held still in between moves."""

    def __init__(self, side: str, rig: Rig, rng: np.random.Generator):
        self.side, self.rig, self.rng = side, rig, rng
        self.sign = 1.0 if side == "right" else -1.0
        self.traj = _PinnedTrajectory(sway_seed=int(rng.integers(1 << 31)))
        self.holds: list[_Hold] = []
        rest = np.array([self.sign * 0.22, -0.25, 0.30]) + rng.normal(0, 0.02, 3)
        self.rest = (rest, approach_rotation(-self.sign * 0.2, np.deg2rad(55)))
        self.traj.start(0.0, *self.rest, WIDTH_OPEN_M)
        self._pin_start: float | None = None

    def _hold(self, kind: str) -> None:
        t0 = self.traj.end_s
        self.traj.hold(self.rng.uniform(0.65, 0.8))
        self.holds.append(_Hold(self.side, kind, t0, self.traj.end_s))

    def board_views(self, n: int, board_centre: np.ndarray) -> None:
        # Views from this hand's side of the table, towards the operator (at -y).
        centre_az = np.arctan2(-1.0, 0.5 * self.sign)
        T_camera_tcp = invert_T(self.rig.T_tcp_camera[self.side])
        for k in range(n):
            tilt = np.deg2rad(self.rng.uniform(5, 40))
            az = centre_az + np.deg2rad(self.rng.uniform(-70, 70))
            normal = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            target = board_centre + np.r_[self.rng.uniform(-0.03, 0.03, 2), 0.0]
            z = -normal
            x = np.array([1.0, 0.0, 0.0]) - z * z[0]
            x /= np.linalg.norm(x)
            roll = Rotation.from_rotvec([0, 0, np.deg2rad(self.rng.uniform(-35, 35))])
            R_table_camera = np.stack([x, np.cross(z, x), z], axis=1) @ roll.as_matrix()
            camera_at = target + self.rng.uniform(0.24, 0.34) * normal
            T_table_tcp = make_T(R_table_camera, camera_at) @ T_camera_tcp
            self.traj.to(
                1.2 if k == 0 else self.rng.uniform(0.55, 0.75),  # the first comes from afar
                T_table_tcp[:3, 3],
                Rotation.from_matrix(T_table_tcp[:3, :3]),
                WIDTH_OPEN_M,
            )
            self._hold("board")

    def _pivot_rotation(self, away_az: float) -> Rotation:
        tilt = np.deg2rad(self.rng.uniform(10, 35))
        az = away_az + np.deg2rad(self.rng.uniform(-80, 80))
        roll = Rotation.from_rotvec([0, 0, np.deg2rad(self.rng.uniform(-40, 40))])
        # approach_rotation's yaw 0 looks along +y; the tool points down and towards az.
        return approach_rotation(az - 0.5 * np.pi, 0.5 * np.pi - tilt) * roll

    def pivots(self, n: int, divot: np.ndarray, board_centre: np.ndarray) -> None:
        # Tilt away from the board, so that the camera looks at the table, not the board.
        away_az = float(np.arctan2(*(divot[:2] - board_centre[:2])[::-1]))
        first = self._pivot_rotation(away_az)
        above = divot - first.apply([0.0, 0.0, 0.06])
        self.traj.to(1.2, above, first, 0.0).to(0.5, divot)
        self._pin_start = self.traj.end_s
        self._hold("pivot")
        for _ in range(n - 1):
            self.traj.to(self.rng.uniform(0.6, 0.8), divot, self._pivot_rotation(away_az))
            t0 = self.traj.end_s
            self._hold("pivot")
            seat = divot + self.rng.normal(0, _DIVOT_PLAY_M, 3)
            self.traj.pins.append((t0, self.traj.end_s, seat))

    def lift(self, divot: np.ndarray) -> None:
        """Out of the divot along the tool axis (after the other hand is done too)."""
        if self._pin_start is None:
            return
        self.traj.pins.insert(0, (self._pin_start, self.traj.end_s, divot.copy()))
        self._pin_start = None
        self.traj.to(0.5, divot - self.traj.orientation.apply([0.0, 0.0, 0.06]))

    def wait_until(self, t_s: float) -> None:
        if self.traj.end_s < t_s:
            self.traj.hold(t_s - self.traj.end_s)

    def go_rest(self) -> None:
        self.traj.to(1.2, *self.rest, WIDTH_OPEN_M)


def _script(
    rig: Rig, rng: np.random.Generator, n_poses: int, n_pivots: int
) -> tuple[Script, list[_Hold]]:
    board_centre = np.array([*BOARD_CENTRE_TABLE_M, 0.0])
    hands = {side: _Operator(side, rig, rng) for side in ("right", "left")}
    for h in hands.values():
        h.wait_until(0.5)
    for looking, pivoting in (("right", "left"), ("left", "right")):
        hands[looking].board_views(n_poses, board_centre)
        hands[pivoting].pivots(n_pivots, DIVOTS_TABLE_M[pivoting], board_centre)
        end = max(h.traj.end_s for h in hands.values())
        for h in hands.values():
            h.wait_until(end)
        hands[pivoting].lift(DIVOTS_TABLE_M[pivoting])
    for h in hands.values():
        h.go_rest()
    end = max(h.traj.end_s for h in hands.values()) + 0.5
    for h in hands.values():
        h.wait_until(end)
    script = Script(right=hands["right"].traj, left=hands["left"].traj, duration_s=end)
    holds = sorted(hands["right"].holds + hands["left"].holds, key=lambda h: h.t_start_s)
    return script, holds


def simulate_calibration(
    out_dir: Path,
    seed: int = 0,
    resolution: tuple[int, int] = (480, 360),
    *,
    n_poses: int = 26,
    n_pivots: int = 20,
    board: CharucoSpec = DEFAULT_BOARD,
    progress: Progress | None = None,
    realism: str = "clean",
    take: int = 0,
) -> Path:
    """Write a calibration recording into ``out_dir`` (new or empty), atomically; return it.

    Same files as :func:`umi_sim.session.simulate` (session.json, MP4 + timestamps per camera,
    tracker logs with glitches and a static reference, ``ground_truth/``), no events. The truth's
    ``calibration`` entry holds the true extrinsics, the board pose and every still hold.

    ``realism="human"``: the rig of ``session_rig(seed, "human")`` with its real lenses and
    non-white tracker noise, as the sessions of that rig have. ``take`` > 0: the same rig
    recorded again, another operator pass and noise.
    """
    if n_poses < 1 or n_pivots < 1:
        raise ValueError("n_poses and n_pivots must be at least 1")
    out_dir = Path(out_dir)
    build_atomically(
        out_dir,
        lambda tmp: _simulate_into(
            tmp,
            seed,
            resolution,
            n_poses,
            n_pivots,
            board,
            progress or (lambda *_: None),
            realism,
            take,
        ),
    )
    return out_dir


def _simulate_into(
    root: Path,
    seed: int,
    resolution: tuple[int, int],
    n_poses: int,
    n_pivots: int,
    board: CharucoSpec,
    progress: Progress,
    realism: str = "clean",
    take: int = 0,
) -> Path:
    rng = session_rngs(seed)
    rig = session_rig(seed, realism)
    if take:  # the same rig, everything else drawn anew
        rng = session_rngs(seed + 7919 * take)
    scene = Scene.generate(seed, [], board=board, board_centre_m=BOARD_CENTRE_TABLE_M)
    script, holds = _script(rig, rng["task"], n_poses, n_pivots)
    # An hour before the session of the same seed: the rig is calibrated, then used.
    epoch_ns = session_epoch_ns(seed) - 3600 * 10**9
    cfg = SimConfig(
        seed=seed, minutes=script.duration_s / 60.0, resolution=resolution, realism=realism
    )
    intrinsics = camera_intrinsics(cfg)
    truth: dict = {"faults": [], "clock": {}, "roles": {}}
    if realism == "human":
        truth["realism"] = {"cameras": {s: lens_record(k) for s, k in intrinsics.items()}}
    frames = {}
    for side in ("right", "left"):
        r = rng[side]
        ft = camera_frame_times(side, script.duration_s, epoch_ns, cfg, r, rng["meta"], truth)
        frames[side] = ft
        write_camera(root, side, ft, script, rig, scene, intrinsics[side], cfg, truth, r, progress)
    logs = write_trackers(
        root, script, rig, script.duration_s, epoch_ns, cfg, truth, rng, error_stream=1 + take
    )
    doc = {
        **identity_fields(seed, epoch_ns),
        "session_id": f"sim-cal-{seed:06d}",
        "purpose": "calibration",
        "task": {
            "task_id": "CAL",
            "brief": CALIBRATION_BRIEF,
            "family": "other",
            "objects": [
                f"ChArUco board {board.squares_x}x{board.squares_y}, {board.square_m * 1000:g} mm "
                f"squares, {board.marker_m * 1000:g} mm {board.dictionary} markers",
                "divot",
            ],
        },
        "cameras": [camera_entry(side, rig, intrinsics[side]) for side in ("right", "left")],
        "trackers": tracker_entries(rig, with_extrinsics=False),
        "grippers": [gripper_entry(side) for side in ("right", "left")],
    }
    write_json(root / "session.json", doc)
    truth["calibration"] = _calibration_truth(rig, scene, board, holds, epoch_ns)
    write_truth(root / "ground_truth", cfg, script, frames, rig, epoch_ns, truth, logs)
    return root


def _calibration_truth(
    rig: Rig, scene: Scene, board: CharucoSpec, holds: list[_Hold], epoch_ns: int
) -> dict:
    if scene.T_world_board is None:
        raise ValueError("the scene has no calibration board")
    T_world_board = rig.T_world_table @ scene.T_world_board
    return {
        "meaning": (
            "world = the static reference tracker's frame; table = the scene's frame; board = "
            "the ChArUco board frame of schemas.charuco; holds are the operator's still spans"
        ),
        "board": board.__dict__,
        "T_table_board": as_list(scene.T_world_board),
        "T_world_board": as_list(T_world_board),
        "T_universe_board": as_list(rig.T_universe_world @ T_world_board),
        "divots_world": {
            side: (rig.T_world_table[:3, :3] @ p + rig.T_world_table[:3, 3]).tolist()
            for side, p in DIVOTS_TABLE_M.items()
        },
        "extrinsics": {
            side: {
                "T_tracker_tcp": as_list(rig.T_tracker_tcp(side)),
                "T_tracker_camera": as_list(rig.T_tracker_camera(side)),
                "T_tcp_camera": as_list(rig.T_tcp_camera[side]),
            }
            for side in ("right", "left")
        },
        "holds": [
            {
                "side": h.side,
                "kind": h.kind,
                "t_start_ns": epoch_ns + int(round(h.t_start_s * 1e9)),
                "t_end_ns": epoch_ns + int(round(h.t_end_s * 1e9)),
            }
            for h in holds
        ],
    }


# --- Sessions at realism ``human``: extrinsics from ``umi calibrate`` -------------------------


@dataclass(frozen=True)
class CalibrationReport:
    """What ``umi calibrate`` made of one calibration recording (a :data:`Calibrate` returns it)."""

    accepted: bool
    reason: str | None
    residual_mm: dict[str, float]  # held-out, per gripper side
    residual_deg: dict[str, float]


# (calibration recording, session folder) -> report; writes the extrinsics into the session's
# session.json when accepted. The simulator cannot import the calibration (another stage): umi/
# hands it in (umi.wiring.calibrate_extrinsics).
Calibrate = Callable[[Path, Path], CalibrationReport]
CALIBRATION_TAKES = 3  # a rejected calibration is recorded again, as an operator would
CALIBRATION_RESOLUTION = (480, 360)  # the board needs pixels; the lens is the same at any size
CALIBRATION_POSES = (15, 11)  # board views, pivots per gripper


def calibrated_extrinsics(
    root: Path, cfg: SimConfig, rig: Rig, calibrate: Calibrate | None, progress: Progress
) -> dict:
    """Give the session in ``root`` (its session.json written) the extrinsics ``umi calibrate``
    finds on a calibration recording of its rig; return the truth's ``realism.extrinsics``: how
    they were found and how far they are from the true ones (true ones when ``calibrate`` is None
    or every take is rejected)."""
    record: dict = {"source": "true: no calibrator was given (umi.wiring.calibrate_extrinsics)"}
    key = (rig_seed(cfg.seed, cfg.realism), id(calibrate))
    if calibrate is not None and key in _CALIBRATED:
        record = {**_CALIBRATED[key][0], "reused": True}
        _write_extrinsics(root, _CALIBRATED[key][1])
    elif calibrate is not None:
        takes = []
        with tempfile.TemporaryDirectory(prefix="umi-sim-calibration-") as tmp:
            for take in range(CALIBRATION_TAKES):
                recording = simulate_calibration(  # the rig's own: the same for all its sessions
                    Path(tmp) / f"take{take}",
                    seed=key[0],
                    resolution=CALIBRATION_RESOLUTION,
                    n_poses=CALIBRATION_POSES[0],
                    n_pivots=CALIBRATION_POSES[1],
                    progress=lambda what, i, n: progress(f"calibration: {what}", i, n),
                    realism="human",
                    take=take,
                )
                report = calibrate(recording, root)
                takes.append({"take": take, **report.__dict__})
                if report.accepted:
                    break
        accepted = takes[-1]["accepted"]
        record = {
            "source": "umi calibrate on a simulated calibration recording of this rig"
            if accepted
            else "true: every calibration take was rejected",
            "rig_seed": key[0],
            "takes": takes,
        }
        written = {
            t["role"]: t["extrinsics"]
            for t in json.loads((root / "session.json").read_text())["trackers"]
            if "extrinsics" in t
        }
        _CALIBRATED[key] = (record, written)
    doc = json.loads((root / "session.json").read_text())
    for tracker in doc["trackers"]:
        side = tracker["role"].removesuffix("_gripper")
        if side in ("right", "left"):
            extrinsics = tracker["extrinsics"]
            errors = {}
            for name, true_T in (
                ("T_tracker_tcp", rig.T_tracker_tcp(side)),
                ("T_tracker_camera", rig.T_tracker_camera(side)),
            ):
                T = np.asarray(extrinsics[name])
                angle = Rotation.from_matrix(T[:3, :3].T @ true_T[:3, :3]).magnitude()
                errors[name] = {
                    "error_mm": round(float(np.linalg.norm(T[:3, 3] - true_T[:3, 3]) * 1e3), 4),
                    "error_deg": round(float(np.rad2deg(angle)), 4),
                }
            record[side] = errors
    return record


# (rig seed, calibrator) -> (record, extrinsics by tracker role): a rig is calibrated once.
_CALIBRATED: dict[tuple[int, int], tuple[dict, dict[str, dict]]] = {}


def _write_extrinsics(root: Path, extrinsics: dict[str, dict]) -> None:
    doc = json.loads((root / "session.json").read_text())
    for tracker in doc["trackers"]:
        if tracker["role"] in extrinsics:
            tracker["extrinsics"] = extrinsics[tracker["role"]]
    write_json(root / "session.json", doc)

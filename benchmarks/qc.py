"""QC detector benchmark: detection near each threshold, false positives, recall, precision.

    python benchmarks/qc.py --json qc.json [--work DIR] [--realism human] [--build-only]

Printed first: the real recordings of ``../shared/fixtures`` (``qc_real.py``: the VIVE tracks'
jitter and jumps, the webcam photos' exposure and blur near the thresholds). Then, on simulated
data (cached under ``--work``; seeds and tasks other than the tests'):

- the clean population (``--realism``, ``human`` by default: human-like motion and sensor effects
  of ``umi simulate --realism``): 2-minute sessions at 320x240 (``POP_*``) until at least
  ``MIN_CLEAN`` episodes. ``fpr`` is the share of them a detector flags; ``clean_episodes`` their
  number;
- ``sweeps``: every detector's fault injected in memory into each clean episode (the image faults
  into every second one) at 0.25x..4x of its threshold (``qc_sweep.py`` says what x means per
  detector), with the detection rate at each;
- simulator faults (``FAULT_SESSIONS``, clean realism, 320x240): the right camera frozen / over- /
  under-exposed at fixed shares of a session, a stuck right gripper; sessions with swapped trackers
  (``SWAP_SEEDS``). The simulator places its frame faults at fixed shares of the session, so the
  seeds were chosen from the task script alone (``placed()``, before any rendering and without
  running a detector) so that those shares fall inside operator episodes. Faults whose frames
  ingest never wrote (outside the episodes, or dropped: motion blur and tag occlusion hide the
  finger tags, so ingest drops those frames as invalid width; a 3 s tracking loss splits the
  episode) are reported as ``outside_episodes`` and not scored;
- the same recording twice (a relabelled copy of a population session ingested beside it);
- on copies of every third clean episode in memory, far beyond the thresholds (``recall``): pose faults
  (a 2-8 cm step, a 0.5-1.5 s tracking loss, 3-6 mm jitter over 1.5 s, the gripper's heading
  turned 45-80 deg away from its usual heading for 0.5 s), a 1.5 s stretch where the finger tags
  are found in 1 of 3 frames (ingest bridges the rest), left and right swapped (arrays and
  extrinsics), and one image fault per episode on one camera's decoded frames (the simulator's own
  25 px motion blur, x2.6 or x0.25 gain, or a frozen image, 0.5-1.5 s).

A fault is found when a flag of its detector overlaps its frames (within 3 frames); precision counts
every flag of a detector on those faulted copies and simulator sessions against the faults of that
kind. A frozen camera that did not move is a still camera: such a freeze (the camera moved less
than 2 mm / 0.3 deg per frame on fewer than 3 of its frames, from the episode's poses) is
``unobservable`` and not scored, and so is a heading turned where the gripper points straight
down (it has no heading on 0.2 s of the span, ``detect_pose.yaw_deg``), and an image fault of
which fewer than 5 frames fall inside an episode (under every image detector's floor). The swap
detector answers ``swapped``,
``consistent`` or ``undecided``; an undecided swap counts as a miss unless neither camera moved
(fewer than 15 such frames): then it is ``unobservable``. Baselines beside the figures: flagging
every episode (detection 1 at every severity, fpr 1, precision = the share of faulted frames) and
flagging none (detection 0, fpr 0).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import shutil
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import qc_real  # noqa: E402  (this script's folder)
import qc_sweep  # noqa: E402
from qc_sweep import overlaps  # noqa: E402

from curate import detect_pose  # noqa: E402
from curate.detect import DETECTOR_NAMES, catalog_flags, check_episode  # noqa: E402
from curate.detect_swap import swap_evidence  # noqa: E402
from curate.episode_view import EpisodeView  # noqa: E402
from curate.flags import EPISODE_DETECTORS, Flag  # noqa: E402
from curate.image_pass import image_stats  # noqa: E402
from schemas import catalog  # noqa: E402
from schemas.atomic import open_atomic  # noqa: E402

# Workers start afresh: forked from a process whose decoder and OpenCV threads ran (building
# the sessions), they could inherit a held lock and wait on it for ever.
_SPAWN = multiprocessing.get_context("spawn")

RESOLUTION = (320, 240)
# Not less: at 160x120 the finger tags of some human-level rigs are too small to read (157 clean
# episodes: 14 flagged under 90 % tag detection while the truth saw the tags in every frame, and
# the gaps split sessions into fragments, 19 episodes where 320x240 gives 10 with no such flag).
POP_RESOLUTION = (320, 240)
POP_MINUTES = 2.0
POP_SEED0 = 1101
MIN_CLEAN = 150
# Of the clean episodes, those that get the image sweeps (decoding and re-measuring frames at
# seven severities is the slow part) and the far-beyond-threshold faults of ``recall``.
IMAGE_SWEEP_EVERY = 2
DEFAULTS_EVERY = 3
FAULT_MINUTES = 0.75
IMAGE_FAULTS = ("frozen_frames", "overexposure", "underexposure", "motion_blur", "tag_occlusion")
FAULT_SESSIONS = {
    513: (*IMAGE_FAULTS, "stuck_gripper"),
    518: (*IMAGE_FAULTS, "long_tracking_loss"),
    528: (*IMAGE_FAULTS, "stuck_gripper"),
    509: IMAGE_FAULTS,
}
SWAP_SEEDS = (321, 322)
DETECTOR_OF = {
    "frozen_frames": "frozen_frames",
    "motion_blur": "motion_blur",
    "overexposure": "exposure",
    "underexposure": "exposure",
    "tag_occlusion": "tag_detection",
    "stuck_gripper": "gripper_stuck",
    "long_tracking_loss": "tracking_loss",
    "swapped_trackers": "swapped_grippers",
    "duplicate": "duplicate",
    "jump": "pose_jump",
    "loss": "tracking_loss",
    "jitter": "jitter",
    "yaw": "yaw",
    "tags": "tag_detection",
    "swap": "swapped_grippers",
    "blur": "motion_blur",
    "over": "exposure",
    "under": "exposure",
    "freeze": "frozen_frames",
}
# The swap detector's second flag (a camera no tracker explains) has no fault of its own here: it
# is scored on the clean episodes only.
SCORED = (*DETECTOR_NAMES, "camera_tracker_mismatch")
# Where the simulator puts its frame faults (umi_sim.session.write_camera): share, length s.
SIM_FAULT_AT = {
    "frozen_frames": (0.3, 1.5),
    "overexposure": (0.54, 2.0),
    "underexposure": (0.66, 2.0),
}


def placed(seed: int, minutes: float) -> list[str]:
    """The frame faults whose span lies inside a START..STOP of the task script of ``seed``
    (how the seeds of ``FAULT_SESSIONS`` were picked; no rendering, no detector)."""
    from umi_sim.session import BRIEFS, Scene, make_rig, make_script, session_rngs

    rng = session_rngs(seed)
    ids = sorted(BRIEFS)
    brief = BRIEFS[ids[seed % len(ids)]]
    scene = Scene.generate(seed, list(brief.objects))
    make_rig(rng["rig"])
    d = minutes * 60
    ev = make_script(brief, scene.object_positions, d, rng["task"]).events
    pairs = zip(ev, ev[1:], strict=False)
    spans = [(a[0], b[0]) for a, b in pairs if a[1] == "START" and b[1] == "STOP"]
    return [
        n
        for n, (share, length) in SIM_FAULT_AT.items()
        if any(
            a + 0.2 <= share * d - length / 2 and share * d + length / 2 <= b - 0.2
            for a, b in spans
        )
    ]


def _sim_ingest(sess: Path, eps: Path, cfg) -> Path:
    from umi.wiring import simulate_session  # at human, extrinsics from umi calibrate
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions

    if not (sess / "session.json").exists():
        shutil.rmtree(sess, ignore_errors=True)
        simulate_session(sess, cfg)
    if not (eps / catalog.EPISODES_FILE).exists():
        ingest_many([sess], eps, IngestOptions())
    return eps


def sim_config(realism: str, **kw):
    from umi_sim.session import SimConfig

    if realism != "clean":
        kw["realism"] = realism  # SimConfig has no such field before realism levels existed
    return SimConfig(**kw)


def sim_tag() -> str:
    """A digest of the simulator's code: a cached population is reused only while it is unchanged."""
    root = Path(__file__).resolve().parents[1] / "umi_sim"
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:10]


def population_dir(work: Path, realism: str) -> Path:
    # Keyed by what makes the sessions, so a change of size never reuses those of another.
    w, h = POP_RESOLUTION
    return work / f"{realism}-{w}x{h}-{POP_MINUTES:g}min-{sim_tag()}"


def build_population(work: Path, realism: str, min_episodes: int) -> dict[str, Path]:
    """Clean sessions of ``realism`` until they hold ``min_episodes`` episodes (cached)."""
    out: dict[str, Path] = {}
    total, seed = 0, POP_SEED0
    root = population_dir(work, realism)
    while total < min_episodes:
        name = f"p{seed}"
        cfg = sim_config(realism, seed=seed, minutes=POP_MINUTES, resolution=POP_RESOLUTION)
        eps = _sim_ingest(root / "sessions" / name, root / "episodes" / name, cfg)
        out[name] = eps
        total += len(episode_rows(eps))
        print(f"built {realism} {name}: {total} clean episodes", file=sys.stderr, flush=True)
        seed += 1
    return out


def build_faults(work: Path, population: dict[str, Path], realism: str) -> dict[str, Path]:
    out = {}
    specs = [(f"f{s}", s, RESOLUTION, f) for s, f in FAULT_SESSIONS.items()]
    specs += [(f"w{s}", s, (480, 360), ("swapped_trackers",)) for s in SWAP_SEEDS]
    for name, seed, res, faults in specs:
        cfg = sim_config("clean", seed=seed, minutes=FAULT_MINUTES, resolution=res, faults=faults)
        out[name] = _sim_ingest(work / "sessions" / name, work / "episodes" / name, cfg)
        print(f"built {name}", file=sys.stderr, flush=True)
    # The same recording twice: a copy of a clean session under another id, into its catalog.
    root = population_dir(work, realism)
    src = root / "sessions" / next(iter(population))
    copy = root / "sessions" / "copy"
    if not copy.exists():
        shutil.copytree(src, copy)
        doc = json.loads((copy / "session.json").read_text())
        doc["session_id"] = doc["session_id"] + "-copy"
        (copy / "session.json").write_text(json.dumps(doc, indent=2))
    dup_eps = root / "episodes" / "dup"
    if not (dup_eps / catalog.EPISODES_FILE).exists():
        from umi_ingest.run import ingest_many
        from umi_ingest.session import IngestOptions

        ingest_many([src, copy], dup_eps, IngestOptions())
    out["dup"] = dup_eps
    return out


def episode_rows(eps: Path) -> list[dict]:
    return catalog.read_rows(eps / catalog.EPISODES_FILE)


def video_range(view: EpisodeView, camera: str) -> tuple[int, int] | None:
    raw = view.meta("umi.session").get(f"source_frames.{camera}")
    return tuple(json.loads(raw)) if raw else None


def moved_frames(T: np.ndarray) -> np.ndarray:
    """Frames whose pose moved over 2 mm or 0.3 deg since the previous one (observability)."""
    d = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    R = np.swapaxes(T[:-1, :3, :3], 1, 2) @ T[1:, :3, :3]
    ang = np.rad2deg(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return np.r_[False, np.nan_to_num((d > 0.002) | (ang > 0.3)).astype(bool)]


def heading(T: np.ndarray, up: np.ndarray) -> np.ndarray:
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    z = T[:, :3, 2]
    return np.rad2deg(np.arctan2(z @ np.cross(up, e1), z @ e1))


def wrap(a):
    return (np.asarray(a) + 180) % 360 - 180


def inject_pose(view: EpisodeView, kind: str, rng) -> tuple[int, int, str]:
    """Fault ``kind`` into one arm of ``view``: its frames ``(start, end)`` and the arm."""
    n, fps = view.n, view.fps
    side = list(view.episode.arms)[int(rng.integers(len(view.episode.arms)))]
    arm = view.episode.arms[side]
    length = {
        "jump": 1,
        "loss": int(rng.uniform(0.5, 1.5) * fps),
        "jitter": int(1.5 * fps),
        "yaw": int(0.5 * fps),
        "tags": int(1.5 * fps),
    }[kind]
    k = int(rng.integers(5, max(6, n - length - 5)))
    length = max(1, min(length, n - k - 1))
    if kind == "jump":
        d = rng.normal(size=3)
        arm.T_world_tcp[k:, :3, 3] += d / np.linalg.norm(d) * rng.uniform(0.02, 0.08)
        return k - 1, k + 1, side
    if kind == "loss":
        arm.pose_valid[k : k + length] = False
        return k, k + length, side
    if kind == "jitter":
        arm.T_world_tcp[k : k + length, :3, 3] += rng.normal(
            0, rng.uniform(3, 6) / 1000 / 3**0.5, (length, 3)
        )
        return k, k + length, side
    if kind == "tags":
        # Tags found in 1 frame of 3: ingest bridges the others (gap = 2 frames to the farther).
        gap = arm.width_gap_ms
        missed = np.arange(k, k + length)[np.arange(length) % 3 != 0]
        gap[missed] = np.maximum(gap[missed], 2000.0 / fps)
        return k, k + length, side
    # Yaw: the span turned about the vertical so that its heading sits 45-80 deg off the arm's
    # usual heading (the median over the episode).
    up = view.world_up()
    h = heading(arm.T_world_tcp, up)
    ok = arm.pose_valid
    mean = np.rad2deg(
        np.arctan2(np.sin(np.deg2rad(h[ok])).mean(), np.cos(np.deg2rad(h[ok])).mean())
    )
    ref = mean + np.median(wrap(h[ok] - mean))
    target = ref + rng.uniform(45, 80) * rng.choice([-1, 1])
    a = np.deg2rad(wrap(target - np.median(h[k : k + length])))
    turn = Rotation.from_rotvec(up * a).as_matrix()
    arm.T_world_tcp[k : k + length, :3, :3] = turn @ arm.T_world_tcp[k : k + length, :3, :3]
    return k, k + length, side


def image_hook(kind: str, cam: str, s: int, e: int, rng):
    from umi_sim.render import _motion_blur

    angle = float(rng.uniform(0, np.pi))
    frozen = {}

    def hook(side, k, rgb):
        if side != cam or not s <= k < e:
            return rgb
        if kind == "blur":
            return _motion_blur(rgb, 25.0, angle)
        if kind in ("over", "under"):
            return cv2.convertScaleAbs(rgb, alpha=2.6 if kind == "over" else 0.25)
        return frozen.setdefault("img", rgb)

    return hook


def swap_arms(view: EpisodeView) -> None:
    arms = view.episode.arms
    arms["right"], arms["left"] = arms["left"], arms["right"]
    cal = view.episode.metadata["umi.calibration"]
    for key in ("T_tracker_tcp", "T_tracker_camera"):
        cal[f"right.{key}"], cal[f"left.{key}"] = cal[f"left.{key}"], cal[f"right.{key}"]


class Score:
    def __init__(self):
        self.found = defaultdict(lambda: [0, 0])  # detector -> [found, instances]
        self.unobservable = defaultdict(int)
        self.outside = defaultdict(int)  # simulator fault kind -> times it landed in no episode
        self.flags = defaultdict(int)
        self.true_flags = defaultdict(int)
        self.neg = defaultdict(lambda: [0, 0])  # detector -> [clean episodes flagged, clean]
        self.misses: list[str] = []
        self.false_alarms: list[str] = []
        self.where = ""
        self.verdicts: dict[str, int] = defaultdict(int)

    _COUNTS = ("found", "unobservable", "outside", "flags", "true_flags", "neg", "verdicts")

    def state(self) -> dict:
        """Plain counts (to hand from a worker process back to the parent)."""
        out: dict = {k: {d: v for d, v in getattr(self, k).items()} for k in self._COUNTS}
        out["misses"], out["false_alarms"] = self.misses, self.false_alarms
        return out

    def merge(self, state: dict) -> None:
        for k in self._COUNTS:
            mine = getattr(self, k)
            for d, v in state[k].items():
                if isinstance(v, list):
                    mine[d][0] += v[0]
                    mine[d][1] += v[1]
                else:
                    mine[d] += v
        self.misses += state["misses"]
        self.false_alarms += state["false_alarms"]

    def instance(self, det: str, hit: bool, what: str = "") -> None:
        self.found[det][1] += 1
        self.found[det][0] += bool(hit)
        if not hit:
            self.misses.append(f"{self.where} {what}".strip())

    def precision(self, flags, truths) -> None:
        for f in flags:
            if f.detector not in DETECTOR_NAMES:
                continue
            self.flags[f.detector] += 1
            self.true_flags[f.detector] += any(
                DETECTOR_OF[k] == f.detector and overlaps((f,), f.detector, s, e)
                for k, s, e in truths
            )

    def negatives(self, flags) -> None:
        """A clean episode: each detector that flags it counts one false positive."""
        for det in SCORED:
            self.neg[det][1] += 1
            mine = [f for f in flags if f.detector == det]
            self.neg[det][0] += bool(mine)
            self.false_alarms += [
                f"{self.where}: {f.reason} (frames {f.frame_start}..{f.frame_end})" for f in mine
            ]


def sim_truths(name, truth, v, score: Score, seen: set) -> list[tuple[str, int, int]]:
    out = []
    if name.startswith("w"):
        return [("swapped_trackers", 0, v.n)]
    for i, f in enumerate(truth.get("faults", [])):
        kind = f["name"]
        if "frames" in f:
            rng_v = video_range(v, f.get("camera", "right_camera"))
            if rng_v is None:
                continue
            s, e = f["frames"][0] - rng_v[0], f["frames"][1] - rng_v[0]
            if e <= 0 or s >= v.n:
                continue
            out.append((kind, max(0, s), min(v.n, e)))
        elif kind == "stuck_gripper":
            out.append((kind, 0, v.n))
        elif kind == "long_tracking_loss":
            t_s = (v.t_ns - truth["host_epoch_ns"]) / 1e9
            inside = np.flatnonzero((t_s >= f["t_start_s"]) & (t_s < f["t_end_s"]))
            if inside.size:
                out.append((kind, int(inside[0]), int(inside[-1]) + 1))
        else:
            continue
        seen.add(i)
    return out


def judge(score: Score, kind, s, e, flags, v, side="right", verdict=None) -> None:
    det = DETECTOR_OF[kind]
    if det == "frozen_frames":
        arm = v.episode.arms.get(side)
        if arm is None or moved_frames(arm.T_world_tcp)[s:e].sum() < 3:
            score.unobservable[det] += 1
            return
    if e - s < 5 and det in ("exposure", "motion_blur", "frozen_frames"):
        # A fragment at an episode's edge, shorter than any image detector's 5-frame floor.
        score.unobservable[det] += 1
        return
    if det == "swapped_grippers" and verdict == "undecided":
        if max(moved_frames(a.T_world_tcp).sum() for a in v.episode.arms.values()) < 15:
            score.unobservable[det] += 1
            return
    score.instance(det, overlaps(flags, det, s, e), f"{kind} {s}..{e} {verdict or ''}")


def heading_defined(v: EpisodeView, side: str, s: int, e: int) -> bool:
    """Whether arm ``side`` has a heading (its approach axis off the vertical, ``yaw_deg``) on at
    least ``YAW_MIN_S`` of frames ``s..e``: a gripper pointing straight down has none to turn."""
    arm = v.episode.arms[side]
    y = detect_pose.yaw_deg(arm.T_world_tcp, arm.pose_valid, v.world_up())[s:e]
    return int(np.isfinite(y).sum()) >= round(detect_pose.YAW_MIN_S * v.fps)


def inject_defaults(score: Score, v: EpisodeView, eps: Path, rng, n_image: int) -> None:
    """The far-beyond-threshold faults of ``recall``, each into a fresh copy of episode ``v``."""
    for kind in ("jump", "loss", "jitter", "yaw", "tags"):
        vi = EpisodeView.open(eps / v.row["path"], v.row)
        s, e, side = inject_pose(vi, kind, rng)
        fl = EPISODE_DETECTORS[DETECTOR_OF[kind]](vi)
        if kind == "yaw" and not heading_defined(v, side, s, e):
            score.unobservable["yaw"] += 1
            continue
        judge(score, kind, s, e, fl, vi)
        score.precision(fl, [(kind, s, e)])
    vi = EpisodeView.open(eps / v.row["path"], v.row)
    vi._images = dict(v._images)  # the same frames: only the arms change
    swap_arms(vi)
    fl = EPISODE_DETECTORS["swapped_grippers"](vi)
    vd = swap_evidence(vi)["verdict"]
    score.verdicts[f"injected {vd}"] += 1
    judge(score, "swap", 0, vi.n, fl, vi, verdict=vd)
    score.precision(fl, [("swap", 0, vi.n)])
    kind = ("blur", "over", "under", "freeze")[n_image % 4]
    cam = list(v.episode.cameras)[int(rng.integers(len(v.episode.cameras)))]
    length = min(int(rng.uniform(0.5, 1.5) * v.fps), v.n - 12)
    if length < 5:
        return
    s = int(rng.integers(5, v.n - length - 5))
    vi = EpisodeView.open(eps / v.row["path"], v.row)
    vi._images = {c: im for c, im in v._images.items() if c != cam}
    K, width = vi.intrinsics(cam)
    hook = image_hook(kind, cam, s, s + length, rng)
    # No optical flow: no image detector uses it (the swap detector, which does, is not run here).
    vi._images[cam] = image_stats(vi.episode.path, cam, vi.t_ns, K, width, hook, motion=False)
    # Every image detector runs on the faulted camera: an exposure fault that the blur detector
    # also flags counts against the blur detector's precision.
    fl = [
        f
        for det in ("motion_blur", "exposure", "frozen_frames")
        for f in EPISODE_DETECTORS[det](vi)
    ]
    judge(score, kind, s, s + length, fl, vi, side=cam)
    score.precision(fl, [(kind, s, s + length)])


def score_session(task: tuple[int, int, str]) -> dict:
    """One clean session (a worker process's task): its episodes' flags and features, the default
    faults and the sweeps on them; plain counts back."""
    si, first, eps_s = task
    eps = Path(eps_s)
    score, sweeps = Score(), qc_sweep.Sweeps()
    rng = np.random.default_rng([2024, si])
    features, flagged, views = {}, {}, []
    for j, row in enumerate(episode_rows(eps)):
        index = first + j
        v = EpisodeView.open(eps / row["path"], row)
        keeper = qc_sweep.FrameKeeper(
            qc_sweep.swept_camera(v.episode.cameras, index // IMAGE_SWEEP_EVERY)
        )
        v.frame_hook = keeper
        res = check_episode(v)
        features[res.episode_id], flagged[res.episode_id] = res.features, res.flags
        score.where = res.episode_id
        if index % DEFAULTS_EVERY == 0:
            inject_defaults(score, v, eps, rng, index // DEFAULTS_EVERY)
        qc_sweep.sweep_pose(v, index, sweeps)
        if index % IMAGE_SWEEP_EVERY == 0:
            qc_sweep.sweep_images(v, index // IMAGE_SWEEP_EVERY, sweeps, keeper.frames)
        views.append(v)
        print(f"  {res.episode_id}: {len(res.flags)} flag(s)", file=sys.stderr, flush=True)
    qc_sweep.sweep_catalog(views, si, sweeps)
    return {
        "score": score.state(),
        "sweeps": sweeps.state(),
        "features": features,
        "flags": {e: [f.as_dict() for f in fl] for e, fl in flagged.items()},
    }


def code_tag() -> str:
    """A digest of the detectors' code and of the injections' (``qc_sweep.py``, ``qc_real.py``): a
    session's cached scores are reused only while it is unchanged (delete ``scores/`` after
    changing how this file scores a session)."""
    root = Path(__file__).resolve().parents[1]
    files = sorted((root / "curate").glob("*.py")) + [root / "schemas" / "qc.py"]
    files += [root / "benchmarks" / "qc_sweep.py", root / "benchmarks" / "qc_real.py"]
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:10]


def _cached(cache: Path, compute) -> dict:
    """``compute()``, kept as JSON at ``cache`` (a rerun with more sessions, or after a crash,
    computes only what is new)."""
    if cache.exists():
        return json.loads(cache.read_text())
    out = compute()
    with open_atomic(cache) as f:
        f.write(json.dumps(out).encode())
    return out


def score_session_cached(task: tuple[int, int, str, str]) -> dict:
    si, first, eps_s, cache_s = task
    return _cached(Path(cache_s), lambda: score_session((si, first, eps_s)))


def score_population(score: Score, sweeps, population: dict[str, Path], jobs: int) -> int:
    """False positives, default faults and sweeps on the clean population; its episode count."""
    tasks, first = [], 0
    tag = code_tag()
    for si, (name, eps) in enumerate(population.items()):
        cache = eps.parent.parent / "scores" / f"{name}-{si}-{first}-{tag}.json"
        cache.parent.mkdir(parents=True, exist_ok=True)
        tasks.append((si, first, str(eps), str(cache)))
        first += len(episode_rows(eps))
    features: dict[str, dict] = {}
    flagged: dict[str, list] = {}
    with ProcessPoolExecutor(jobs, mp_context=_SPAWN) as pool:
        for out in pool.map(score_session_cached, tasks):
            score.merge(out["score"])
            sweeps.merge(out["sweeps"])
            features.update(out["features"])
            flagged.update({e: [Flag(**f) for f in fl] for e, fl in out["flags"].items()})
    cat = catalog_flags(features)  # duplicates and stuck grippers across the whole population
    for eid, flags in flagged.items():
        score.where = eid
        score.negatives(flags + cat.get(eid, []))
    return first


def score_fault_session(task: tuple[str, str, str, str]) -> dict:
    """One simulator-fault session, or the duplicate pair (a worker process's task); its counts
    kept as JSON at ``task[3]``."""
    name, eps_s, truth_s, cache_s = task

    def compute() -> dict:
        score, eps = Score(), Path(eps_s)
        truth = json.loads(Path(truth_s).read_text()) if truth_s else {}
        results, views = {}, {}
        for row in episode_rows(eps):
            v = EpisodeView.open(eps / row["path"], row)
            results[row["episode_id"]], views[row["episode_id"]] = check_episode(v), v
        cat = catalog_flags({e: r.features for e, r in results.items()})
        seen: set = set()
        for eid, res in results.items():
            flags = res.flags + cat.get(eid, [])
            v = views[eid]
            score.where = eid
            verdict = res.features.get("swap", {}).get("verdict")
            if name == "dup":
                if eid.split("_ep")[0].endswith("-copy"):
                    score.instance("duplicate", overlaps(flags, "duplicate", 0, v.n))
                    score.precision(flags, [("duplicate", 0, v.n)])
                continue
            truths = sim_truths(name, truth, v, score, seen)
            for kind, s, e in truths:
                judge(score, kind, s, e, flags, v, verdict=verdict)
                if kind == "swapped_trackers":
                    score.verdicts[verdict] += 1
            score.precision(flags, truths)
        for i, f in enumerate(truth.get("faults", [])):
            if i not in seen and f["name"] not in ("swapped_trackers",):
                score.outside[f["name"]] += 1
        print(f"  scored {name}", file=sys.stderr, flush=True)
        return score.state()

    return _cached(Path(cache_s), compute)


def fault_tasks(folders: dict[str, Path], work: Path) -> list[tuple[str, str, str, str]]:
    tag, tasks = code_tag(), []
    for name, eps in folders.items():
        truth = (
            "" if name == "dup" else str(work / "sessions" / name / "ground_truth" / "truth.json")
        )
        cache = eps.parent.parent / "scores" / f"{name}-{tag}.json"
        cache.parent.mkdir(parents=True, exist_ok=True)
        tasks.append((name, str(eps), truth, str(cache)))
    return tasks


def near_threshold_targets(sweeps: dict[str, list[dict]]) -> dict[str, dict]:
    out = {}
    for det, rows in sweeps.items():
        at = {r["severity_x"]: r["detection_rate"] for r in rows}
        hi, lo = at.get(1.5), at.get(0.5)
        out[det] = {
            "at_1.5x": hi,
            "at_0.5x": lo,
            "met": hi is not None and lo is not None and hi >= 0.9 and lo <= 0.1,
        }
    return out


def print_table(real: dict, sweeps: dict, per: dict) -> None:
    print("real recordings (../shared/fixtures):")
    for line in qc_real.summary_lines(real):
        print(f"  {line}")
    xs = qc_sweep.SEVERITIES
    print("\ndetection rate by fault severity (x = multiples of the detector's threshold):")
    print(f"  {'detector':<16}" + "".join(f"{x:>7g}x" for x in xs) + "      n   fpr  precision")
    for det, rows in sweeps.items():
        rates = "".join(
            f"{r['detection_rate']:>8.2f}" if r["detection_rate"] is not None else f"{'-':>8}"
            for r in rows
        )
        n = min(r["injections"] for r in rows)
        d = per.get(det, {})
        fpr = f"{d['fpr']:.3f}" if d.get("fpr") is not None else "-"
        prec = f"{d['precision']:.2f}" if d.get("precision") is not None else "-"
        print(f"  {det:<16}{rates}{n:>7}  {fpr:>5}  {prec:>9}")
        for kind in rows[0].get("by_kind", {}):
            print(f"    {kind:<14}" + "".join(f"{r['by_kind'][kind]:>8.2f}" for r in rows))
    print("  (flag every episode: 1.00 at every severity, fpr 1; flag none: 0.00, fpr 0)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/umi-qc-bench"))
    ap.add_argument("--realism", default="human", help="clean population: clean or human")
    ap.add_argument("--min-clean", type=int, default=MIN_CLEAN, help="clean episodes at least")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes for the clean sessions")
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument(
        "--no-sim-faults", action="store_true", help="the clean population only (a quick look)"
    )
    args = ap.parse_args()
    t0 = time.time()
    population = build_population(args.work, args.realism, args.min_clean)
    folders = {} if args.no_sim_faults else build_faults(args.work, population, args.realism)
    t_build = time.time() - t0
    if args.build_only:
        return
    real_cache = args.work / f"real-{code_tag()}.json"
    if real_cache.exists():
        real = json.loads(real_cache.read_text())
    else:
        real = qc_real.measure()
        with open_atomic(real_cache) as f:
            f.write(json.dumps(real).encode())
    score = Score()
    sweeps = qc_sweep.Sweeps()
    n_clean = score_population(score, sweeps, population, args.jobs)
    with ProcessPoolExecutor(args.jobs, mp_context=_SPAWN) as pool:
        for state in pool.map(score_fault_session, fault_tasks(folders, args.work)):
            score.merge(state)
    per = {}
    for det in SCORED:
        fd, inst = score.found.get(det, [0, 0])
        neg_f, neg_n = score.neg.get(det, [0, 0])
        per[det] = {
            "instances": inst,
            "found": fd,
            "recall": fd / inst if inst else None,
            "unobservable": score.unobservable.get(det, 0),
            "flags": score.flags.get(det, 0),
            "precision": score.true_flags[det] / score.flags[det] if score.flags.get(det) else None,
            "clean_episodes": neg_n,
            "clean_flagged": neg_f,
            "fpr": neg_f / neg_n if neg_n else None,
        }
    recalls = [d["recall"] for d in per.values() if d["recall"] is not None]
    fprs = [d["fpr"] for d in per.values() if d["fpr"] is not None]
    table = sweeps.table()
    out = {
        "realism": args.realism,
        "recall_min": min(recalls) if recalls else None,
        "fpr_max": max(fprs) if fprs else None,
        "clean_episodes": n_clean,
        "sweeps": table,
        "sweep_unobservable": dict(sweeps.unobservable),
        "near_threshold": near_threshold_targets(table),
        "precision": {d: v["precision"] for d, v in per.items()},
        "fpr": {d: v["fpr"] for d, v in per.items()},
        "per_detector": per,
        "real_recordings": real,
        "baselines": {
            "flag_every_episode": {"detection_rate": 1.0, "fpr": 1.0},
            "flag_none": {"detection_rate": 0.0, "fpr": 0.0},
        },
        "swap_verdicts": dict(score.verdicts),
        "sim_faults_outside_episodes": dict(score.outside),
        "misses": score.misses,
        "false_alarms_on_clean": score.false_alarms,
        "data": {
            "population": f"{len(population)} sessions of {POP_MINUTES} min at "
            f"{POP_RESOLUTION[0]}x{POP_RESOLUTION[1]}, realism {args.realism}",
            "fault_sessions": sorted(folders),
        },
        "build_s": round(t_build, 1),
        "total_s": round(time.time() - t0, 1),
        "targets": {
            "recall_min": 0.95,
            "fpr_max": 0.02,
            "detection_at_1.5x_min": 0.9,
            "detection_at_0.5x_max": 0.1,
            "precision_motion_blur_min": 0.9,
        },
    }
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    print_table(real, table, per)
    print(
        f"\nclean episodes {n_clean} ({args.realism}); recall_min {out['recall_min']}; "
        f"fpr_max {out['fpr_max']}"
    )
    if not args.json:
        print(text)


if __name__ == "__main__":
    main()

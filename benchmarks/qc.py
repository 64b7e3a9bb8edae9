"""QC detector benchmark: recall, precision and false-positive rate per detector.

    python benchmarks/qc.py --json qc.json [--work DIR] [--build-only]

Data (320x240, seeds and tasks other than the tests'; cached under ``--work``):

- clean sessions (``CLEAN_SEEDS``, 1 min each): ``fpr`` is the share of their episodes a detector
  flags (about 60 episodes, so one flag is under 2 %);
- simulator faults (``FAULT_SESSIONS``): the right camera frozen / over- / under-exposed at fixed
  shares of a session, a stuck right gripper; sessions with swapped trackers (``SWAP_SEEDS``). The
  simulator places its frame faults at fixed shares of the session, so the seeds were chosen from
  the task script alone (``placed()``, before any rendering and without running a detector) so that
  those shares fall inside operator episodes. Faults whose frames ingest never wrote (outside the
  episodes, or dropped: motion blur and tag occlusion hide the finger tags, so ingest drops those
  frames as invalid width; a 3 s tracking loss splits the episode) are reported as
  ``outside_episodes`` and not scored;
- the same recording twice (a relabelled copy of a clean session ingested beside it);
- on copies of every clean episode in memory: pose faults (a 2-8 cm step, a 0.5-1.5 s tracking loss,
  3-6 mm jitter over 1.5 s, the gripper's heading turned 45-80 deg away from its usual heading for
  0.5 s), a 1.5 s stretch where the finger tags are found in 1 of 3 frames (ingest bridges the
  rest), left and right swapped (arrays and extrinsics), and one image fault per episode on one
  camera's decoded frames (the simulator's own 25 px motion blur, x2.6 or x0.25 gain, or a frozen
  image, 0.5-1.5 s).

A fault is found when a flag of its detector overlaps its frames (within 3 frames); precision counts
every flag of a detector against the faults of that kind. A frozen camera that did not move is a
still camera: such a freeze (the camera moved less than 2 mm / 0.3 deg per frame on fewer than 3 of
its frames, from the episode's poses) is ``unobservable`` and not scored, and so is an image fault
of which fewer than 5 frames fall inside an episode (under every image detector's floor). The swap
detector answers ``swapped``, ``consistent`` or ``undecided``; an undecided swap counts as a miss
unless neither camera moved (fewer than 15 such frames): then it is ``unobservable``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curate.detect import DETECTOR_NAMES, catalog_flags, check_episode  # noqa: E402
from curate.episode_view import EpisodeView  # noqa: E402
from curate.flags import EPISODE_DETECTORS  # noqa: E402
from schemas import catalog  # noqa: E402

RESOLUTION = (320, 240)
CLEAN_SEEDS = (331, 332, 333, 334)
CLEAN_MINUTES = 1.0
FAULT_MINUTES = 0.75
IMAGE_FAULTS = ("frozen_frames", "overexposure", "underexposure", "motion_blur", "tag_occlusion")
FAULT_SESSIONS = {
    513: (*IMAGE_FAULTS, "stuck_gripper"),
    518: (*IMAGE_FAULTS, "long_tracking_loss"),
    528: (*IMAGE_FAULTS, "stuck_gripper"),
    509: IMAGE_FAULTS,
}
# Sessions of the first version of this benchmark (480x360, 0.75 min), kept: more clean episodes.
LEGACY = {
    **{f"c{s}": (s, ()) for s in (301, 302, 303, 304)},
    "f311": (311, (*IMAGE_FAULTS, "stuck_gripper", "long_tracking_loss")),
    "f312": (312, (*IMAGE_FAULTS, "stuck_gripper")),
    "f313": (313, IMAGE_FAULTS),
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
SLACK = 3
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


def build(work: Path) -> dict[str, Path]:
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    out = {}
    specs = [(f"c{s}", s, CLEAN_MINUTES, ()) for s in CLEAN_SEEDS]
    specs += [(f"f{s}", s, FAULT_MINUTES, f) for s, f in FAULT_SESSIONS.items()]
    specs += [(f"w{s}", s, FAULT_MINUTES, ("swapped_trackers",)) for s in SWAP_SEEDS]
    specs += [(n, s, FAULT_MINUTES, f) for n, (s, f) in LEGACY.items()]
    for name, seed, minutes, faults in specs:
        res = RESOLUTION if name not in LEGACY and not name.startswith("w") else (480, 360)
        sess, eps = work / "sessions" / name, work / "episodes" / name
        if not (sess / "session.json").exists():
            shutil.rmtree(sess, ignore_errors=True)
            cfg = SimConfig(seed=seed, minutes=minutes, resolution=res, faults=tuple(faults))
            simulate(sess, cfg)
        if not (eps / catalog.EPISODES_FILE).exists():
            ingest_many([sess], eps, IngestOptions())
        print(f"built {name}", flush=True)
        out[name] = eps
    # The same recording twice: a copy of a clean session under another id, into its catalog.
    src, copy = work / "sessions" / f"c{CLEAN_SEEDS[0]}", work / "sessions" / "copy"
    if not copy.exists():
        shutil.copytree(src, copy)
        doc = json.loads((copy / "session.json").read_text())
        doc["session_id"] = doc["session_id"] + "-copy"
        (copy / "session.json").write_text(json.dumps(doc, indent=2))
    dup_eps = work / "episodes" / "dup"
    if not (dup_eps / catalog.EPISODES_FILE).exists():
        ingest_many([src, copy], dup_eps, IngestOptions())
    out["dup"] = dup_eps
    return out


def episode_rows(eps: Path) -> list[dict]:
    return catalog.read_rows(eps / catalog.EPISODES_FILE)


def video_range(view: EpisodeView, camera: str) -> tuple[int, int] | None:
    raw = view.meta("umi.session").get(f"source_frames.{camera}")
    return tuple(json.loads(raw)) if raw else None


def overlaps(flags, detector, s, e) -> bool:
    return any(
        f.detector == detector and f.frame_start < e + SLACK and f.frame_end > s - SLACK
        for f in flags
    )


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


def inject_pose(view: EpisodeView, kind: str, rng) -> tuple[int, int]:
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
        return k - 1, k + 1
    if kind == "loss":
        arm.pose_valid[k : k + length] = False
        return k, k + length
    if kind == "jitter":
        arm.T_world_tcp[k : k + length, :3, 3] += rng.normal(
            0, rng.uniform(3, 6) / 1000 / 3**0.5, (length, 3)
        )
        return k, k + length
    if kind == "tags":
        # Tags found in 1 frame of 3: ingest bridges the others (gap = 2 frames to the farther).
        gap = arm.width_gap_ms
        missed = np.arange(k, k + length)[np.arange(length) % 3 != 0]
        gap[missed] = np.maximum(gap[missed], 2000.0 / fps)
        return k, k + length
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
    return k, k + length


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


# Session-wide faults and the detectors they may legitimately trip: their episodes still count as
# clean for every other detector.
SESSION_WIDE = {
    "swapped_trackers": {"swapped_grippers"},
    "stuck_gripper": {"gripper_stuck", "tag_detection"},
}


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
                DETECTOR_OF[k] == f.detector
                and f.frame_start < e + SLACK
                and f.frame_end > s - SLACK
                for k, s, e in truths
            )

    def negatives(self, flags, truths) -> None:
        tripped = set()
        for k, _, _ in truths:
            tripped |= SESSION_WIDE.get(k, set(DETECTOR_NAMES))
        for det in DETECTOR_NAMES:
            if det in tripped:
                continue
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/umi-qc-bench"))
    ap.add_argument("--build-only", action="store_true")
    args = ap.parse_args()
    t0 = time.time()
    folders = build(args.work)
    t_build = time.time() - t0
    if args.build_only:
        return
    score = Score()
    rng = np.random.default_rng(2024)
    verdicts = defaultdict(int)
    n_image = 0
    for name, eps in folders.items():
        truth = {}
        if name != "dup":
            truth = json.loads(
                (args.work / "sessions" / name / "ground_truth" / "truth.json").read_text()
            )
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
                    verdicts[verdict] += 1
            score.precision(flags, truths)
            score.negatives(flags, truths)
            if not name.startswith("c"):
                continue
            # Faults injected into fresh copies of this clean episode.
            for kind in ("jump", "loss", "jitter", "yaw", "tags"):
                vi = EpisodeView.open(eps / v.row["path"], v.row)
                s, e = inject_pose(vi, kind, rng)
                fl = EPISODE_DETECTORS[DETECTOR_OF[kind]](vi)
                judge(score, kind, s, e, fl, vi)
                score.precision(fl, [(kind, s, e)])
            vi = EpisodeView.open(eps / v.row["path"], v.row)
            vi._images = dict(v._images)  # the same frames: only the arms change
            swap_arms(vi)
            fl = EPISODE_DETECTORS["swapped_grippers"](vi)
            from curate.detect_swap import swap_evidence

            vd = swap_evidence(vi)["verdict"]
            verdicts[f"injected {vd}"] += 1
            judge(score, "swap", 0, vi.n, fl, vi, verdict=vd)
            score.precision(fl, [("swap", 0, vi.n)])
            kind = ("blur", "over", "under", "freeze")[n_image % 4]
            n_image += 1
            cam = list(v.episode.cameras)[int(rng.integers(len(v.episode.cameras)))]
            length = min(int(rng.uniform(0.5, 1.5) * v.fps), v.n - 12)
            s = int(rng.integers(5, v.n - length - 5))
            vi = EpisodeView.open(
                eps / v.row["path"], v.row, image_hook(kind, cam, s, s + length, rng)
            )
            vi._images = {c: im for c, im in v._images.items() if c != cam}
            fl = EPISODE_DETECTORS[DETECTOR_OF[kind]](vi)
            judge(score, kind, s, s + length, fl, vi, side=cam)
            score.precision(fl, [(kind, s, s + length)])
        for i, f in enumerate(truth.get("faults", [])):
            if i not in seen and f["name"] not in ("swapped_trackers",):
                score.outside[f["name"]] += 1
    per = {}
    for det in DETECTOR_NAMES:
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
    out = {
        "recall_min": min(recalls) if recalls else None,
        "fpr_max": max(fprs) if fprs else None,
        "clean_episodes": min(d["clean_episodes"] for d in per.values()),
        "per_detector": per,
        "swap_verdicts": dict(verdicts),
        "sim_faults_outside_episodes": dict(score.outside),
        "misses": score.misses,
        "false_alarms_on_clean": score.false_alarms,
        "build_s": round(t_build, 1),
        "total_s": round(time.time() - t0, 1),
        "targets": {"recall_min": 0.95, "fpr_max": 0.02},
    }
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

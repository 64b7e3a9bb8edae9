"""Ingest benchmark: speed against the decode floor, and pose accuracy against simple baselines.

    python benchmarks/ingest.py --json out.json [--minutes 1] [--resolution 1440x1080] [--repeat 3]

On one simulated two-camera session, measured in the same run (these machines are noisy):
- ``decode_floor_ratio``: ingest wall time / wall time of only decoding the same videos once
  (the fastest of ``--repeat`` alternating runs of each);
- ``realtime_factor``: recorded seconds / ingest wall seconds;
- ``pos_rmse_mm`` / ``rot_err_deg``: TCP pose error at the episode frames against ground truth,
  for ``interp`` (linear + SLERP between trusted samples), ``kf_forward`` (a forward-only filterpy
  Kalman filter) and ``ours`` (what ingest wrote into the episode MCAPs), all queried at the same
  frame times and passed through the same world frame and extrinsics;
- ``offset_err_ms``: the estimated camera-to-tracker offset minus the true one (right camera).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.poses import T_from_pos_quat_xyzw  # noqa: E402
from schemas.session import load_session  # noqa: E402
from umi_ingest.fusion.baselines import interpolate_poses, kf_forward  # noqa: E402
from umi_ingest.fusion.fuse import clean_samples  # noqa: E402
from umi_ingest.fusion.reference import world_from_reference  # noqa: E402
from umi_ingest.inputs import read_inputs  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402


def decode_only(session: Path) -> float:
    """Seconds to decode every camera's video once, the way ingest's decoder is set up."""
    doc = load_session(session)
    t0 = time.perf_counter()
    for cam in doc["cameras"]:
        with av.open(str(session / cam["video_file"])) as c:
            stream = c.streams.video[0]
            stream.thread_type = "AUTO"
            for _ in c.decode(stream):
                pass
    return time.perf_counter() - t0


def episode_poses(out: Path, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, T_world_tcp) of every episode frame ingest wrote for one arm."""
    ts, Ts = [], []
    for path in sorted(out.glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, msg, pose in reader.iter_decoded_messages(topics=[f"/{side}_tcp/pose"]):
                p, q = pose.pose.position, pose.pose.orientation
                ts.append(msg.log_time)
                Ts.append(T_from_pos_quat_xyzw([p.x, p.y, p.z], [q.x, q.y, q.z, q.w]))
    return np.asarray(ts, dtype=np.int64), np.asarray(Ts).reshape(-1, 4, 4)


def errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    ok = np.isfinite(T).all(axis=(1, 2))
    d = np.linalg.norm(T[ok, :3, 3] - T_true[ok, :3, 3], axis=1)
    R = Rotation.from_matrix(np.swapaxes(T_true[ok, :3, :3], 1, 2) @ T[ok, :3, :3])
    return float(np.sqrt(np.mean(d**2)) * 1e3), float(np.sqrt(np.mean(R.magnitude() ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--resolution", default="1440x1080")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None, help="keep the session here (reused)")
    ap.add_argument("--repeat", type=int, default=3, help="ingest runs timed (the fastest counts)")
    args = ap.parse_args()
    # A session too short for a whole task clip has no episode to score.
    w, h = (int(v) for v in args.resolution.split("x"))
    work = args.workdir or Path(tempfile.mkdtemp(prefix="umi-bench-"))
    session = work / f"session-{args.seed}-{args.minutes:g}-{w}x{h}"
    if not (session / "ground_truth" / "truth.json").exists():
        print(f"simulating {args.minutes:g} min at {w}x{h} into {session} ...", flush=True)
        simulate(session, SimConfig(seed=args.seed, minutes=args.minutes, resolution=(w, h)))
    truth = json.loads((session / "ground_truth" / "truth.json").read_text())

    # Decode and ingest alternate, each timed --repeat times (the floor once more, so that it
    # is measured on both sides of every ingest); each side keeps its fastest run, as timeit
    # does: a slower run measures the machine's other tenants, not the code.
    out = work / "episodes"
    decode_s = [decode_only(session)]
    ingest_s = []
    for _ in range(args.repeat):
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        (outcome,) = ingest_many([session], out, IngestOptions())
        ingest_s.append(time.perf_counter() - t0)
        decode_s.append(decode_only(session))
    t_ingest, floor = min(ingest_s), min(decode_s)

    inputs = read_inputs(session)
    t_ref, T_ref, ok_ref, _ = clean_samples(inputs.logs["static_reference"])
    world, _ = world_from_reference((t_ref, T_ref, ok_ref))
    result = {"pos_rmse_mm": {}, "rot_err_deg": {}}
    per_method = {"interp": [], "kf_forward": [], "ours": []}
    for side in ("right", "left"):
        t_frames, T_ours = episode_poses(out, side)
        gt = np.load(session / "ground_truth" / f"{side}_camera.npz")
        # Truth at each written frame: the frame whose true exposure is nearest.
        i = np.abs(gt["t_exposure_host_ns"][None, :] - t_frames[:, None]).argmin(axis=1)
        T_true = gt["T_world_tcp"][i]
        t, T, trusted, _ = clean_samples(inputs.logs[f"{side}_gripper"])
        T = world.to_world(t, T)
        T_tcp = np.asarray(inputs.trackers[f"{side}_gripper"]["extrinsics"]["T_tracker_tcp"])
        T_interp, _ = interpolate_poses(t, T, trusted, t_frames)
        T_kf, _ = kf_forward(t, T, trusted, t_frames)
        per_method["interp"].append((T_interp @ T_tcp, T_true))
        per_method["kf_forward"].append((T_kf @ T_tcp, T_true))
        per_method["ours"].append((T_ours, T_true))
    if not outcome.episodes:
        raise SystemExit("the session produced no episode: use more --minutes")
    for name, pairs in per_method.items():
        T = np.concatenate([p[0] for p in pairs])
        T_true = np.concatenate([p[1] for p in pairs])
        pos, rot = errors(T, T_true)
        result["pos_rmse_mm"][name] = pos
        result["rot_err_deg"][name] = float(np.rad2deg(rot))

    est = outcome.clock["right_camera"]["offset_ms"]
    recorded_s = args.minutes * 60
    result.update(
        {
            "resolution": f"{w}x{h}",
            "minutes": args.minutes,
            "episodes": len(outcome.episodes),
            "frames_in": outcome.frames_in,
            "frames_written": outcome.frames_written,
            "ingest_s": t_ingest,
            "decode_only_s": floor,
            "ingest_runs_s": ingest_s,
            "decode_runs_s": decode_s,
            "decode_floor_ratio": t_ingest / floor,
            "realtime_factor": recorded_s / t_ingest,
            "offset_err_ms": est - truth["clock"]["right_camera"]["offset_ms"],
            "offset_confidence": outcome.clock["right_camera"]["confidence"],
        }
    )
    r = result
    print(f"\n{'method':12s} {'pos RMSE mm':>12s} {'rot err deg':>12s}")
    for name in per_method:
        print(f"{name:12s} {r['pos_rmse_mm'][name]:12.3f} {r['rot_err_deg'][name]:12.3f}")
    print(
        f"\nours / interp = {r['pos_rmse_mm']['ours'] / r['pos_rmse_mm']['interp']:.3f}, "
        f"ours / kf_forward = {r['pos_rmse_mm']['ours'] / r['pos_rmse_mm']['kf_forward']:.3f}"
    )
    print(
        f"ingest {t_ingest:.1f} s, decode only {floor:.1f} s: decode_floor_ratio "
        f"{r['decode_floor_ratio']:.2f}; realtime_factor {r['realtime_factor']:.2f}; "
        f"offset_err_ms {r['offset_err_ms']:+.2f} (confidence {r['offset_confidence']:.2f})"
    )
    args.json.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

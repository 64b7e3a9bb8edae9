"""Ingest benchmark: speed against the decode floor, and pose accuracy against simple baselines.

    python benchmarks/ingest.py --json out.json [--minutes 1] [--resolution 1440x1080] [--repeat 3]

On one simulated two-camera session, measured in the same run (these machines are noisy):
- ``decode_floor_ratio``: ingest wall time / wall time of only decoding the same videos once,
  with ingest's parallelism and decoder settings: each camera in its own thread, both at once
  (ingest's one thread per camera pass), FFmpeg frame+slice threading ``AUTO`` (the fastest of
  ``--repeat`` alternating runs of each; ``decode_floor_ratio_runs``: the ratio of each ingest
  run to the floors timed either side of it, with its spread);
- ``decode_floor_ratio_sequential``: the same against decoding the cameras one after the other
  (the floor this benchmark used before: it flatters ingest); ``parallel_speedup``: sequential
  floor / concurrent floor, the part of that flattery that is only decoding in more threads;
- ``floor_threads`` / ``measured_threads``: what each side ran (camera threads, codec threading,
  and the most OS threads seen at once, FFmpeg's workers included); ``codec``, ``resolution``;
- ``realtime_factor``: recorded seconds / ingest wall seconds;
- ``pos_rmse_mm`` / ``rot_err_deg``: TCP pose error at the episode frames against ground truth,
  for ``interp`` (linear + SLERP between trusted samples), ``kf_forward`` (a forward-only filterpy
  Kalman filter) and ``ours`` (what ingest wrote into the episode MCAPs), all queried at the same
  frame times and passed through the same world frame and extrinsics;
- ``offset_err_ms``: the estimated camera-to-tracker offset minus the true one (right camera);
  ``offset_err_ms_by_camera`` every camera's, ``max_abs_offset_err_ms`` the worst of them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import av
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.fairness import PeakThreads, peak_of, spread  # noqa: E402
from schemas.poses import T_from_pos_quat_xyzw  # noqa: E402
from schemas.session import load_session  # noqa: E402
from umi_ingest.fusion.baselines import interpolate_poses, kf_forward  # noqa: E402
from umi_ingest.fusion.fuse import clean_samples  # noqa: E402
from umi_ingest.fusion.reference import world_from_reference  # noqa: E402
from umi_ingest.inputs import read_inputs  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402

CODEC_THREAD_TYPE = "AUTO"  # as umi_ingest.camera.video.H264Passthrough sets it


def _decode_camera(video: Path) -> dict:
    with av.open(str(video)) as c:
        stream = c.streams.video[0]
        stream.thread_type = CODEC_THREAD_TYPE
        n = 0
        for _ in c.decode(stream):
            n += 1
        cc = stream.codec_context
        return {"codec": cc.name, "frames": n, "codec_thread_count": cc.thread_count}


def decode_only(session: Path, concurrent: bool = True) -> tuple[float, int | None, list[dict]]:
    """(seconds, peak OS threads, per camera info) to decode every camera's video once, the way
    ingest's decoder is set up: with ``concurrent`` each camera in its own thread, all at once
    (as ``umi_ingest.session.ingest_session`` runs its camera passes), else one after another."""
    doc = load_session(session)
    videos = [session / cam["video_file"] for cam in doc["cameras"]]
    with PeakThreads() as peak:
        t0 = time.perf_counter()
        if concurrent:
            with ThreadPoolExecutor(len(videos)) as pool:
                info = list(pool.map(_decode_camera, videos))
        else:
            info = [_decode_camera(v) for v in videos]
        seconds = time.perf_counter() - t0
    return seconds, (peak.peak, peak.added), info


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

    # Decode and ingest alternate, each timed --repeat times (the floors once more, so that they
    # are measured on both sides of every ingest); each side keeps its fastest run, as timeit
    # does: a slower run measures the machine's other tenants, not the code.
    out = work / "episodes"
    conc_s, seq_s, ingest_s, floor_peaks, seq_peaks, ingest_peaks = [], [], [], [], [], []

    def floors() -> list[dict]:
        s_, p_, info_ = decode_only(session, concurrent=True)
        conc_s.append(s_)
        floor_peaks.append(p_)
        s_, p_, _ = decode_only(session, concurrent=False)
        seq_s.append(s_)
        seq_peaks.append(p_)
        return info_

    cam_info = floors()
    for _ in range(args.repeat):
        shutil.rmtree(out, ignore_errors=True)
        with PeakThreads() as peak:
            t0 = time.perf_counter()
            (outcome,) = ingest_many([session], out, IngestOptions())
            ingest_s.append(time.perf_counter() - t0)
        ingest_peaks.append((peak.peak, peak.added))
        floors()
    t_ingest, floor, floor_seq = min(ingest_s), min(conc_s), min(seq_s)
    # Each ingest run against the floors timed just before and after it (the faster of the two).
    ratio_runs = [t / min(conc_s[i], conc_s[i + 1]) for i, t in enumerate(ingest_s)]
    ratio_seq_runs = [t / min(seq_s[i], seq_s[i + 1]) for i, t in enumerate(ingest_s)]
    speedup_runs = [a / b for a, b in zip(seq_s, conc_s, strict=True)]
    n_cams = len(cam_info)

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
    offsets = {
        cam: c["offset_ms"] - truth["clock"][cam]["offset_ms"] for cam, c in outcome.clock.items()
    }
    recorded_s = args.minutes * 60
    result.update(
        {
            "resolution": f"{w}x{h}",
            "minutes": args.minutes,
            "episodes": len(outcome.episodes),
            "frames_in": outcome.frames_in,
            "frames_written": outcome.frames_written,
            "codec": sorted({c["codec"] for c in cam_info}),
            "cameras": n_cams,
            "ingest_s": t_ingest,
            "decode_only_s": floor,
            "decode_only_sequential_s": floor_seq,
            "ingest_runs_s": ingest_s,
            "decode_runs_s": conc_s,
            "decode_sequential_runs_s": seq_s,
            "decode_floor_ratio": t_ingest / floor,
            "decode_floor_ratio_runs": ratio_runs,
            "decode_floor_ratio_spread": spread(ratio_runs),
            "decode_floor_ratio_sequential": t_ingest / floor_seq,
            "decode_floor_ratio_sequential_spread": spread(ratio_seq_runs),
            "parallel_speedup": floor_seq / floor,
            "parallel_speedup_spread": spread(speedup_runs),
            "floor_threads": {
                "camera_threads": n_cams,
                "codec_thread_type": CODEC_THREAD_TYPE,
                "codec_thread_count": [c["codec_thread_count"] for c in cam_info],
                **peak_of(floor_peaks),
                "decode": "PyAV container decode, frames not converted",
            },
            "sequential_floor_threads": {
                "camera_threads": 1,
                "codec_thread_type": CODEC_THREAD_TYPE,
                **peak_of(seq_peaks),
            },
            "measured_threads": {
                "camera_threads": n_cams,
                "tracker_fusion_threads": 1,
                "codec_thread_type": CODEC_THREAD_TYPE,
                **peak_of(ingest_peaks),
                "decode": "H264Passthrough(decode='gray'): luma plane view",
            },
            "realtime_factor": recorded_s / t_ingest,
            "offset_err_ms": est - truth["clock"]["right_camera"]["offset_ms"],
            "offset_confidence": outcome.clock["right_camera"]["confidence"],
            "offset_err_ms_by_camera": offsets,
            "max_abs_offset_err_ms": max(abs(v) for v in offsets.values()),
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
    sp = r["decode_floor_ratio_spread"]
    print(
        f"ingest {t_ingest:.1f} s, decode only {floor:.1f} s ({n_cams} cameras at once; "
        f"{floor_seq:.1f} s one after another): decode_floor_ratio "
        f"{r['decode_floor_ratio']:.2f} (runs {sp['min']:.2f}..{sp['max']:.2f}), sequential "
        f"{r['decode_floor_ratio_sequential']:.2f}, parallel_speedup "
        f"{r['parallel_speedup']:.2f}; peak threads floor {r['floor_threads']['peak_os_threads']}"
        f", ingest {r['measured_threads']['peak_os_threads']}; "
        f"realtime_factor {r['realtime_factor']:.2f}; "
        f"offset_err_ms {r['offset_err_ms']:+.2f} (confidence {r['offset_confidence']:.2f})"
    )
    args.json.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Clock alignment benchmark: the camera-to-tracker offset estimated from the data, against truth.

    python benchmarks/clock.py --json PATH [--resolution 1440x1080] [--minutes 0.5]
                               [--cases 2:25,7:55,...] [--cache DIR]

For each case (simulator seed, offset in ms) a session is simulated (``umi_sim``, default
glitches, both cameras) and each camera is aligned as :func:`umi_ingest.clock.align_session`
does, from frames decoded once (as ingest feeds them). Per camera: the offset error (estimate -
truth, ms), the confidence and method, the device-clock drift error (ppm), and the cost: decoding
(ms per frame, PyAV, scaled to 320 px by the decoder) and the image-motion part (features,
optical flow, homography; ms per frame, on those frames). Cameras whose hand (nearly) never
moves get no estimate or a low confidence; they are listed and counted, but not in the error
figures.

Figures, over every camera of every session (the worst camera named, not one camera of one
session): ``max_abs_err_ms`` over cameras with confidence >= 0.5 (target <= 2; ``worst_camera``
says which, ``p95_abs_err_ms`` / ``median_abs_err_ms`` the tail and a typical one), the same over
every camera with an estimate whatever its confidence (``max_abs_err_ms_any_confidence``,
``worst_camera_any_confidence``), the worst drift (``worst_drift_camera``) and each cost's worst
camera (``*_max`` beside the means),
``confident_wrong`` (confidence >= 0.5 and |error| > 2 ms; target 0), and the image-motion cost
per frame, wall and one-core CPU (``image_cpu_ms_per_frame``; target < 2 at 480x360 equivalent:
the work is done at 320 px whatever the input). ``--cache DIR`` keeps the simulated sessions
between runs (1440x1080 ones take minutes each).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.raw_logs import read_timestamps_csv  # noqa: E402
from umi_ingest import clock  # noqa: E402
from umi_ingest.clock.session import MAX_MOTION_FRAMES  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402

# Seeds over the simulator's task families (fold, press, wipe, tidy, shake and pour), offsets over
# the range real rigs show (a few ms to about 0.1 s).
DEFAULT_CASES = "2:25,7:55,4:40,9:10,3:80,0:33,1:60"
CONFIDENT = 0.5
TARGET_MS = 2.0


def parse_cases(text: str) -> list[tuple[int, float]]:
    out = []
    for item in text.split(","):
        seed, offset = item.split(":")
        out.append((int(seed), float(offset)))
    return out


def session_for(cache: Path, seed: int, offset_ms: float, minutes: float, res: tuple[int, int]):
    path = cache / f"seed{seed}_off{offset_ms:g}_{minutes:g}min_{res[0]}x{res[1]}"
    if not (path / "session.json").is_file():
        simulate(path, SimConfig(seed=seed, minutes=minutes, resolution=res, offset_ms=offset_ms))
    return path


def measure_camera(session: Path, name: str, max_frames: int) -> dict:
    truth = json.loads((session / "ground_truth" / "truth.json").read_text())["clock"][name]
    doc = json.loads((session / "session.json").read_text())
    cam = next(c for c in doc["cameras"] if c["name"] == name)
    ts = read_timestamps_csv(session / cam["timestamps_file"])

    start = time.perf_counter()
    frames = list(clock.decode_gray(session / cam["video_file"]))
    decode_s = time.perf_counter() - start

    # The image-motion part alone, on every frame with a timestamp row.
    t_video = np.zeros(len(frames), dtype=np.int64)
    rows = ts.frame_index < len(frames)
    fit = clock.device_to_host(ts)
    t_video[ts.frame_index[rows]] = fit.t_arrival_host_ns(ts.device_time_ns[rows])
    select = np.zeros(len(frames), dtype=bool)
    select[ts.frame_index[rows]] = True
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one core's cost, whatever else runs on the machine
    start, cpu = time.perf_counter(), time.process_time()
    clock.camera_rotation_rate(frames, cam["intrinsics"], t_video, select=select)
    image_s, image_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    cv2.setNumThreads(threads)

    start = time.perf_counter()
    al = clock.align_session(session, name, frames=frames, max_frames=max_frames)
    align_s = time.perf_counter() - start
    est = al.estimate
    err_ms = al.offset_ms - truth["offset_ms"]
    return {
        "session": session.name,
        "camera": name,
        "truth_offset_ms": truth["offset_ms"],
        "offset_ms": al.offset_ms,
        "err_ms": err_ms,
        "confidence": al.confidence,
        "method": est.method,
        "stderr_ms": est.stderr_ns / 1e6,
        "peak_correlation": est.peak_correlation,
        "second_peak_ratio": est.second_peak_ratio,
        "translation_gain": est.translation_gain,
        "motion_rms": est.motion_rms,
        "n_samples": est.n_samples,
        "confident_wrong": bool(al.confidence >= CONFIDENT and abs(err_ms) > TARGET_MS),
        "drift_ppm": al.clock.drift_ppm,
        "drift_err_ppm": al.clock.drift_ppm - truth["drift_ppm"],
        "n_frames": len(frames),
        "decode_ms_per_frame": 1e3 * decode_s / max(len(frames), 1),
        "image_ms_per_frame": 1e3 * image_s / max(int(select.sum()), 1),
        "image_cpu_ms_per_frame": 1e3 * image_cpu_s / max(int(select.sum()), 1),
        "align_s": align_s,
    }


def _who(row: dict, *keys: str) -> dict:
    return {"session": row["session"], "camera": row["camera"]} | {k: row[k] for k in keys}


def _worst(rows: list[dict], key: str) -> dict | None:
    if not rows:
        return None
    row = max(rows, key=lambda r: abs(r[key]))
    return _who(row, key, "confidence", "method")


def summarise(rows: list[dict]) -> dict:
    sure = [r for r in rows if r["confidence"] >= CONFIDENT]
    errs = np.abs([r["err_ms"] for r in sure]) if sure else np.zeros(0)
    estimated = [r for r in rows if r["confidence"] > 0 and np.isfinite(r["err_ms"])]
    costs = {
        k: max(rows, key=lambda r, k=k: r[k])
        for k in ("image_ms_per_frame", "image_cpu_ms_per_frame", "decode_ms_per_frame", "align_s")
    }
    return {
        "n_sessions": len({r["session"] for r in rows}),
        "n_cameras": len(rows),
        "n_confident": len(sure),
        "n_low_confidence": sum(0 < r["confidence"] < CONFIDENT for r in rows),
        "n_no_estimate": sum(r["confidence"] == 0 for r in rows),
        "max_abs_err_ms": float(errs.max()) if len(errs) else None,
        "median_abs_err_ms": float(np.median(errs)) if len(errs) else None,
        "within_2ms": int(np.sum(errs <= TARGET_MS)),
        "confident_wrong": int(sum(r["confident_wrong"] for r in rows)),
        "max_abs_drift_err_ppm": float(max(abs(r["drift_err_ppm"]) for r in rows)),
        "image_ms_per_frame": float(np.mean([r["image_ms_per_frame"] for r in rows])),
        "image_cpu_ms_per_frame": float(np.mean([r["image_cpu_ms_per_frame"] for r in rows])),
        "decode_ms_per_frame": float(np.mean([r["decode_ms_per_frame"] for r in rows])),
        "align_s_mean": float(np.mean([r["align_s"] for r in rows])),
        "p95_abs_err_ms": float(np.percentile(errs, 95)) if len(errs) else None,
        "worst_camera": _worst(sure, "err_ms"),
        "max_abs_err_ms_any_confidence": (
            float(max(abs(r["err_ms"]) for r in estimated)) if estimated else None
        ),
        "worst_camera_any_confidence": _worst(estimated, "err_ms"),
        "worst_drift_camera": _worst(rows, "drift_err_ppm"),
        "lowest_confidence_camera": _who(
            min(rows, key=lambda r: r["confidence"]), "confidence", "err_ms"
        ),
        **{f"{k}_max": float(r[k]) for k, r in costs.items()},
        "worst_cost_camera": {k: _who(r, k) for k, r in costs.items()},
    }


def print_table(rows: list[dict], summary: dict, res: tuple[int, int]) -> None:
    head = (
        f"{'session':<28} {'camera':<13} {'truth':>7} {'est':>7} {'err':>6} {'conf':>5} "
        f"{'se':>5} {'drift±':>7} {'img':>5} {'cpu':>5} {'dec':>5}  method"
    )
    print(
        f"clock alignment at {res[0]}x{res[1]} (ms unless stated; drift± ppm; img, cpu: image "
        "motion wall and one-core CPU, dec: decoding, ms per frame)"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['session']:<28} {r['camera']:<13} {r['truth_offset_ms']:7.2f} "
            f"{r['offset_ms']:7.2f} {r['err_ms']:+6.2f} {r['confidence']:5.2f} "
            f"{r['stderr_ms']:5.2f} {r['drift_err_ppm']:+7.2f} {r['image_ms_per_frame']:5.2f} "
            f"{r['image_cpu_ms_per_frame']:5.2f} {r['decode_ms_per_frame']:5.2f}  {r['method']}"
        )
    print("-" * len(head))
    for key, value in summary.items():
        if isinstance(value, float):
            print(f"{key:>30}: {value:.3f}")
        elif isinstance(value, dict) and "session" in value:
            rest = ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                for k, v in value.items()
                if k not in ("session", "camera")
            )
            print(f"{key:>30}: {value['session']} {value['camera']} ({rest})")
        elif key != "worst_cost_camera":
            print(f"{key:>30}: {value}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, required=True, help="write the results here")
    parser.add_argument("--resolution", default="480x360", help="WxH of the simulated cameras")
    parser.add_argument("--minutes", type=float, default=0.5)
    parser.add_argument("--cases", default=DEFAULT_CASES, help="seed:offset_ms,...")
    parser.add_argument("--cache", type=Path, help="keep simulated sessions here")
    parser.add_argument(
        "--max-frames",
        type=int,
        default=MAX_MOTION_FRAMES,
        help="image motion on at most this many frames (ingest's default)",
    )
    args = parser.parse_args(argv)
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    res = (w, h)

    with tempfile.TemporaryDirectory(prefix="clock-bench-") as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        rows = []
        for seed, offset_ms in parse_cases(args.cases):
            session = session_for(cache, seed, offset_ms, args.minutes, res)
            for name in ("right_camera", "left_camera"):
                rows.append(measure_camera(session, name, args.max_frames))
                print(
                    f"  {session.name} {name}: err {rows[-1]['err_ms']:+.2f} ms, "
                    f"confidence {rows[-1]['confidence']:.2f}",
                    file=sys.stderr,
                    flush=True,
                )
    summary = summarise(rows)
    print_table(rows, summary, res)
    result = {
        "benchmark": "clock",
        "resolution": list(res),
        "minutes": args.minutes,
        "cases": args.cases,
        "max_frames": args.max_frames,
        "target_abs_err_ms": TARGET_MS,
        "confident_threshold": CONFIDENT,
        "summary": summary,
        "cameras": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

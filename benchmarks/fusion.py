"""Pose fusion benchmark: interpolation vs a forward Kalman filter vs ours, at camera frame times.

    python benchmarks/fusion.py [--json PATH] [--seed 7] [--minutes 2] [--seeds 3]

1. Simulates a session (``umi_sim``, the default glitches: outlier bursts, dropouts, duplicated
   and out-of-order rows) and fuses both gripper trackers three ways, each from the same cleaned
   samples: ``interp`` (linear + SLERP between trusted samples), ``interp_gated`` (the same
   between only the samples our gate accepts: the gain from gating alone), ``kf_forward`` (a
   causal filterpy Kalman filter with the same models and gate), ``ours``
   (:func:`umi_ingest.fusion.fuse.fuse_tracker`). TCP poses (world frame from the static
   reference, extrinsics from session.json) are compared with ground truth at the true exposure
   times, on the frames all of them call valid, so the clock-offset estimate is not part of this
   benchmark.
2. Runs the fusion on the real libsurvive recordings in ``../shared/fixtures/vive_libsurvive``
   and counts what it rejected, by reason (skipped with a note when the folder is absent), the
   fraction of frames valid, and the largest valid frame-to-frame rotation and position step, with
   the largest rotation step the accepted raw samples between two frames do not make
   (``max_unsupported_step_deg``: the fused step minus the raw one).
3. The failure modes of real libsurvive recordings (issue 17), synthetic from smooth truth plus the
   corruption (``umi_sim.vive_failures``: sparse support, solver spins of 9 and 18 deg per update,
   a 970 Hz correction sawtooth, equal stamps at 1 kHz, mocap-like jitter), over ``--seeds``
   seeds: per case, ours against ``interp`` (linear + SLERP between trusted samples, the trivial
   baseline, same samples and frames): fraction of frames valid, largest valid frame-to-frame
   rotation and position step, valid steps over 20 deg that the truth does not make, switches,
   and position / rotation error against the truth (median, p95, p99, max). Targets: no valid
   rotation step over 20 deg the motion does not make; >= 90 % frames valid through the sawtooth;
   mocap-like jitter: no switch, every frame away from a dropout (and the first 0.1 s) valid.

Figures: ``pos_rmse_mm`` and ``rot_err_deg`` (RMS geodesic angle) per method, and beside them
the tails, pooled over both arms: ``pos_median_mm``, ``pos_p95_mm``, ``pos_p99_mm``,
``pos_max_mm`` (``rot_*_deg`` the same; ``pos_mm`` / ``rot_deg``: all of them per method). RMSE
is dominated by a few outlier frames; the median is a typical frame. ``gains``: error ratios
(RMSE, median, p95, p99) of ``interp / interp_gated`` (gating), ``interp_gated / ours``
(smoothing: what the filter adds over interpolating the same accepted samples) and ``interp /
ours`` (both). Targets: ours <= 0.5 x interp and <= 0.8 x kf_forward in position RMSE.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.poses import invert_T  # noqa: E402
from schemas.raw_logs import read_tracker_log  # noqa: E402
from umi_ingest.fusion.baselines import interpolate_poses, kf_forward  # noqa: E402
from umi_ingest.fusion.fuse import (  # noqa: E402
    FusionConfig,
    Reject,
    clean_samples,
    fuse_tracker,
    world_from_reference,
)
from umi_ingest.libsurvive import read_libsurvive  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402
from umi_sim.trackers import NORMAL, OUTLIER  # noqa: E402
from umi_sim.vive_failures import CASES  # noqa: E402

FIXTURES = ROOT.parent / "shared" / "fixtures" / "vive_libsurvive"
# The handheld tracker with glitches; a still one (noise floor); and an Index controller swung far
# faster than a gripper moves (~6 m/s, ~2500 deg/s), outside the hand model on purpose.
REAL = (
    ("nan_crash_windows.rec.gz", "T20"),
    ("haagh-tracking.rec.gz", "replay_T20"),
    ("haagh-tracking.rec.gz", "replay_KN1"),
)
METHODS = ("interp", "interp_gated", "kf_forward", "ours")
TARGETS = {"interp": 0.5, "kf_forward": 0.8}


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return np.degrees((Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude())


def _stats(x: np.ndarray) -> dict:
    return {
        "rms": float(np.sqrt(np.mean(x**2))),
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


GAIN_STATS = ("rms", "median", "p95", "p99")
GAINS = {
    "gating": ("interp", "interp_gated"),
    "smoothing": ("interp_gated", "ours"),
    "total": ("interp", "ours"),
}


def bench_sim(seed: int, minutes: float, config: FusionConfig) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        session = simulate(
            Path(tmp) / "s", SimConfig(seed=seed, minutes=minutes, resolution=(96, 72))
        ).session_dir
        doc = json.loads((session / "session.json").read_text())
        trackers = {t["role"]: t for t in doc["trackers"]}

        def log(role: str):
            tr = trackers[role]
            return read_tracker_log(session / tr["pose_log"], tr["pose_format"])

        world, ref_report = world_from_reference(log("static_reference"))
        T_world_universe = invert_T(world.T_universe_world)
        truth_uw = json.loads((session / "ground_truth" / "truth.json").read_text())
        d = invert_T(np.asarray(truth_uw["T_universe_world"])) @ world.T_universe_world
        out: dict = {
            "reference": {
                "error_mm": float(np.linalg.norm(d[:3, 3]) * 1e3),
                "error_deg": float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())),
                "n_outliers": ref_report.n_outliers,
                "shifts": ref_report.shifts,
            },
            "trackers": {},
        }
        pooled = {m: ([], []) for m in METHODS}
        for side in ("right", "left"):
            tr = trackers[f"{side}_gripper"]
            with np.load(session / "ground_truth" / f"{side}_camera.npz") as z:
                q, truth_tcp = z["t_exposure_host_ns"], z["T_world_tcp"]
            with np.load(session / "ground_truth" / "trackers" / f"{tr['serial']}.npz") as z:
                kind_rows = z["kind"]
            T_tracker_tcp = np.asarray(tr["extrinsics"]["T_tracker_tcp"])
            t, T, trusted, clean = clean_samples(log(f"{side}_gripper"))
            kind = kind_rows[clean.source_row]

            results, seconds = {}, {}
            start = time.perf_counter()
            results["interp"] = interpolate_poses(t, T, trusted, q)
            seconds["interp"] = time.perf_counter() - start
            start = time.perf_counter()
            results["kf_forward"] = kf_forward(t, T, trusted, q, config=config)
            seconds["kf_forward"] = time.perf_counter() - start
            start = time.perf_counter()
            fused = fuse_tracker(t, T, trusted, q, config=config)
            seconds["ours"] = time.perf_counter() - start
            results["ours"] = (fused.T, fused.valid)
            start = time.perf_counter()
            results["interp_gated"] = interpolate_poses(t, T, trusted & fused.accepted, q)
            seconds["interp_gated"] = time.perf_counter() - start
            results = {m: results[m] for m in METHODS}

            common = np.logical_and.reduce([v for _, v in results.values()])
            without_gated = [v for m, (_, v) in results.items() if m != "interp_gated"]
            row: dict = {
                "n_samples": len(t),
                "n_frames": len(q),
                "n_frames_compared": int(common.sum()),
                "n_frames_lost_to_interp_gated": int(np.logical_and.reduce(without_gated).sum())
                - int(common.sum()),
                "clean": clean.as_dict(),
                "outlier_recall": float(fused.rejected[kind == OUTLIER].mean()),
                "n_outliers": int((kind == OUTLIER).sum()),
                "normal_rejected_fraction": float(fused.rejected[kind == NORMAL].mean()),
                "fusion": fused.report.as_dict() | {"tracks": len(fused.report.tracks)},
                "methods": {},
            }
            for m, (Tq, valid) in results.items():
                tcp = T_world_universe @ Tq[common] @ T_tracker_tcp
                e_mm = np.linalg.norm(tcp[:, :3, 3] - truth_tcp[common, :3, 3], axis=1) * 1e3
                e_deg = _angle_deg(tcp[:, :3, :3], truth_tcp[common, :3, :3])
                pooled[m][0].append(e_mm)
                pooled[m][1].append(e_deg)
                row["methods"][m] = {
                    "pos_mm": _stats(e_mm),
                    "rot_deg": _stats(e_deg),
                    "valid_fraction": float(valid.mean()),
                    "seconds": round(seconds[m], 3),
                }
            out["trackers"][side] = row
        pos = {m: np.concatenate(pooled[m][0]) for m in METHODS}
        rot = {m: np.concatenate(pooled[m][1]) for m in METHODS}
        out["pos_rmse_mm"] = {m: float(np.sqrt(np.mean(pos[m] ** 2))) for m in METHODS}
        out["rot_err_deg"] = {m: float(np.sqrt(np.mean(rot[m] ** 2))) for m in METHODS}
        out["pos_median_mm"] = {m: float(np.median(pos[m])) for m in METHODS}
        out["pos_mm"] = {m: _stats(pos[m]) for m in METHODS}
        out["rot_deg"] = {m: _stats(rot[m]) for m in METHODS}
        for key in ("p95", "p99", "max"):
            out[f"pos_{key}_mm"] = {m: out["pos_mm"][m][key] for m in METHODS}
        for key in ("median", "p95", "p99", "max"):
            out[f"rot_{key}_deg"] = {m: out["rot_deg"][m][key] for m in METHODS}
        out["gains"] = {
            name: {
                "pos": {k: out["pos_mm"][a][k] / out["pos_mm"][b][k] for k in GAIN_STATS},
                "rot": {k: out["rot_deg"][a][k] / out["rot_deg"][b][k] for k in GAIN_STATS},
            }
            for name, (a, b) in GAINS.items()
        }
        ours = out["pos_rmse_mm"]["ours"]
        out["targets"] = {
            f"ours <= {k} x {m}": bool(ours <= k * out["pos_rmse_mm"][m])
            for m, k in TARGETS.items()
        }
        return out


def _steps(T: np.ndarray, valid: np.ndarray):
    """Frame-to-frame rotation (deg) and position (mm) steps between consecutive valid frames,
    and the index of each step's first frame."""
    j = np.flatnonzero(valid[1:] & valid[:-1])
    deg = _angle_deg(T[j, :3, :3], T[j + 1, :3, :3])
    mm = np.linalg.norm(T[j + 1, :3, 3] - T[j, :3, 3], axis=1) * 1e3
    return deg, mm, j


def _max0(x: np.ndarray) -> float:
    return float(x.max()) if len(x) else 0.0


def _errors(Tq: np.ndarray, valid: np.ndarray, truth: np.ndarray) -> dict:
    if not valid.any():
        return {"pos_mm": None, "rot_deg": None}
    e_mm = np.linalg.norm(Tq[valid, :3, 3] - truth[valid, :3, 3], axis=1) * 1e3
    e_deg = _angle_deg(Tq[valid, :3, :3], truth[valid, :3, :3])
    return {"pos_mm": _stats(e_mm), "rot_deg": _stats(e_deg)}


def bench_failures(config: FusionConfig, seeds: int) -> dict:
    """Section 3 of the module docstring: each failure case over ``seeds`` seeds, pooled."""
    out: dict = {}
    for name, make in CASES.items():
        per_method: dict = {
            m: {"T": [], "valid": [], "truth": [], "deg": [], "mm": []} for m in ("interp", "ours")
        }
        row: dict = {"seeds": seeds, "n_samples": 0, "n_frames": 0, "seconds_ours": 0.0}
        unsupported = {"interp": 0, "ours": 0}
        switches, away_valid, corrupt_rejected, corrupt_n = 0, [], 0, 0
        for seed in range(seeds):
            case = make(seed)
            t, T, trusted, clean = clean_samples(case.log())
            start = time.perf_counter()
            fused = fuse_tracker(t, T, trusted, case.frame_t_ns, config=config)
            row["seconds_ours"] += time.perf_counter() - start
            results = {
                "interp": interpolate_poses(t, T, trusted, case.frame_t_ns),
                "ours": (fused.T, fused.valid),
            }
            truth_deg, _, _ = _steps(case.truth_frames, np.ones(len(case.frame_t_ns), bool))
            for m, (Tq, valid) in results.items():
                per_method[m]["T"].append(Tq)
                per_method[m]["valid"].append(valid)
                per_method[m]["truth"].append(case.truth_frames)
                # Steps per seed: pooled frames of two seeds are no frame-to-frame step.
                deg, mm, j = _steps(Tq, valid)
                per_method[m]["deg"].append(deg)
                per_method[m]["mm"].append(mm)
                unsupported[m] += int(((deg > 20.0) & (truth_deg[j] <= 20.0)).sum())
            switches += fused.report.n_switches
            corrupt = case.corrupt[clean.source_row]
            corrupt_rejected += int(fused.rejected[corrupt].sum())
            corrupt_n += int(corrupt.sum())
            s = (case.frame_t_ns - case.t_ns.min()) * 1e-9
            near = s < 0.1  # a track confirms over its first samples
            for a, b in case.dropouts_s:
                near |= (s > a - 0.05) & (s < b + 0.05)
            away_valid.append(fused.valid[~near])
            row["n_samples"] += len(t)
            row["n_frames"] += len(case.frame_t_ns)
        row["seconds_ours"] = round(row["seconds_ours"], 3)
        row["n_switches"] = switches
        row["corrupt_rejected_fraction"] = corrupt_rejected / corrupt_n if corrupt_n else None
        row["frames_valid_away_from_dropouts"] = float(np.concatenate(away_valid).mean())
        row["methods"] = {}
        for m, d in per_method.items():
            Tq, valid, truth, deg, mm = (
                np.concatenate(d[k]) for k in ("T", "valid", "truth", "deg", "mm")
            )
            row["methods"][m] = {
                "frames_valid_fraction": float(valid.mean()),
                "max_valid_step_deg": _max0(deg),
                "max_valid_step_mm": _max0(mm),
                "valid_steps_over_20deg_not_in_truth": unsupported[m],
                **_errors(Tq, valid, truth),
            }
        ours = row["methods"]["ours"]
        targets = {"no valid rotation step over 20 deg the truth lacks": unsupported["ours"] == 0}
        if name == "correction_sawtooth":
            targets[">= 90 % frames valid"] = ours["frames_valid_fraction"] >= 0.9
        if name == "mocap_jitter":
            targets["no switch, all frames away from dropouts valid"] = (
                switches == 0 and row["frames_valid_away_from_dropouts"] == 1.0
            )
        row["targets"] = targets
        out[name] = row
    return out


def bench_real(config: FusionConfig) -> dict:
    if not FIXTURES.exists():
        return {"skipped": f"{FIXTURES} not found"}
    out = {}
    for name, device in REAL:
        path = FIXTURES / name
        if not path.exists():
            out[name] = {"skipped": "file not found"}
            continue
        t, T, trusted, clean = clean_samples(read_libsurvive(path)[device])
        frames = np.arange(t[0], t[-1], 33_333_333)
        start = time.perf_counter()
        fused = fuse_tracker(t, T, trusted, np.concatenate([t, frames]), config=config)
        seconds = time.perf_counter() - start
        n = len(t)
        reason, valid = fused.reason, fused.valid
        p, R = T[:, :3, 3], T[:, :3, :3]
        step_m = np.linalg.norm(np.diff(p, axis=0), axis=1)
        step_deg = _angle_deg(R[:-1], R[1:])
        jumps = np.flatnonzero((step_m > 0.05) | (step_deg > 10))
        acc = fused.accepted & valid[:n]
        dev_mm = np.linalg.norm(fused.T[:n][acc, :3, 3] - p[acc], axis=1) * 1e3
        dev_deg = _angle_deg(fused.T[:n][acc, :3, :3], R[acc])
        rejected_at = (t[fused.rejected] - t[0]) * 1e-9
        fv = valid[n:]
        deg, mm, j = _steps(fused.T[n:], fv)
        # The accepted raw samples' own rotation between the samples bracketing each step.
        t_acc, R_acc = t[fused.accepted], R[fused.accepted]
        a = np.clip(np.searchsorted(t_acc, frames[j]) - 1, 0, len(t_acc) - 1)
        b = np.clip(np.searchsorted(t_acc, frames[j + 1]), 0, len(t_acc) - 1)
        raw_deg = _angle_deg(R_acc[a], R_acc[b]) if len(j) else np.zeros(0)
        out[f"{name}/{device}"] = {
            "n_samples": n,
            "duration_s": float((t[-1] - t[0]) * 1e-9),
            "clean": clean.as_dict(),
            "rejected_by_reason": {f.name: int(((reason & f) != 0).sum()) for f in Reject},
            "n_rejected": int(fused.rejected.sum()),
            "rejected_in_first_second": int((rejected_at < 1.0).sum()),
            "jumps_gt_5cm_or_10deg": len(jumps),
            "jumps_rejected": int((fused.rejected[jumps] | fused.rejected[jumps + 1]).sum()),
            "n_tracks": fused.report.n_tracks,
            "n_switches": fused.report.n_switches,
            "n_dropped_tracks": fused.report.n_dropped_tracks,
            "frames_valid_fraction": float(fv.mean()),
            "max_valid_step_deg": _max0(deg),
            "max_valid_step_mm": _max0(mm),
            "max_unsupported_step_deg": _max0(np.maximum(deg - raw_deg, 0.0)),
            "interp_frames_valid_fraction": float(
                interpolate_poses(t, T, trusted, frames)[1].mean()
            ),
            "deviation_from_accepted_mm": _stats(dev_mm),
            "deviation_from_accepted_deg": _stats(dev_deg),
            "seconds": round(seconds, 3),
        }
    return out


def _print(result: dict) -> None:
    sim = result["sim"]
    print(f"Simulated session: seed {result['seed']}, {result['minutes']} min")
    print(
        f"{'method':<14}{'pos RMSE mm':>12}{'median':>9}{'p95':>9}{'p99':>9}{'max':>9}"
        f"{'rot RMS deg':>13}{'median':>9}{'p99':>9}{'max':>9}"
    )
    for m in METHODS:
        pm, rd = sim["pos_mm"][m], sim["rot_deg"][m]
        print(
            f"{m:<14}{pm['rms']:>12.3f}{pm['median']:>9.3f}{pm['p95']:>9.3f}{pm['p99']:>9.3f}"
            f"{pm['max']:>9.3f}{rd['rms']:>13.4f}{rd['median']:>9.4f}{rd['p99']:>9.4f}"
            f"{rd['max']:>9.4f}"
        )
    for name, (a, b) in GAINS.items():
        g = sim["gains"][name]["pos"]
        print(
            f"  {name} gain ({a} / {b}), position: RMSE {g['rms']:.2f}x, median"
            f" {g['median']:.2f}x, p95 {g['p95']:.2f}x, p99 {g['p99']:.2f}x"
        )
    for side, row in sim["trackers"].items():
        times = ", ".join(f"{m} {row['methods'][m]['seconds']:.2f} s" for m in METHODS)
        print(
            f"  {side}: {row['n_samples']} samples, {row['n_frames_compared']}/{row['n_frames']}"
            f" frames compared; outlier recall {row['outlier_recall']:.3f} of"
            f" {row['n_outliers']}, normal rejected {row['normal_rejected_fraction']:.4f}; {times}"
        )
    ref = sim["reference"]
    print(f"  world from reference: {ref['error_mm']:.3f} mm, {ref['error_deg']:.4f} deg")
    for name, ok in sim["targets"].items():
        print(f"  target {name}: {'met' if ok else 'NOT met'}")
    print("Real VIVE recordings (libsurvive):")
    for name, row in result["real"].items():
        if "skipped" in row:
            print(f"  {name}: skipped ({row['skipped']})")
            continue
        print(
            f"  {name}: {row['n_samples']} samples, rejected {row['n_rejected']}"
            f" {row['rejected_by_reason']} ({row['rejected_in_first_second']} in the first"
            f" second); jumps >5 cm/>10 deg rejected {row['jumps_rejected']}/"
            f"{row['jumps_gt_5cm_or_10deg']}; {row['n_tracks']} tracks, {row['n_switches']}"
            f" switches, {row['n_dropped_tracks']} dropped; frames valid"
            f" {row['frames_valid_fraction']:.3f}; deviation from accepted samples median"
            f" {row['deviation_from_accepted_mm']['median']:.2f} mm, p95"
            f" {row['deviation_from_accepted_mm']['p95']:.2f} mm; largest valid step"
            f" {row['max_valid_step_deg']:.1f} deg / {row['max_valid_step_mm']:.1f} mm, beyond"
            f" the accepted samples' {row['max_unsupported_step_deg']:.2f} deg"
        )
    print(f"VIVE failure modes (synthetic, {result['seeds']} seeds each), ours vs interp:")
    for name, row in result["failures"].items():
        print(f"  {name}: {row['n_samples']} samples, {row['n_frames']} frames")
        for m, r in row["methods"].items():
            pm, rd = r["pos_mm"], r["rot_deg"]
            err = (
                "no valid frame"
                if pm is None
                else f"pos mm median {pm['median']:.2f} p95 {pm['p95']:.2f} p99 {pm['p99']:.2f}"
                f" max {pm['max']:.2f}; rot deg median {rd['median']:.3f} p95 {rd['p95']:.3f}"
                f" p99 {rd['p99']:.3f} max {rd['max']:.2f}"
            )
            print(
                f"    {m:<7} valid {r['frames_valid_fraction']:.3f}; largest valid step"
                f" {r['max_valid_step_deg']:.1f} deg / {r['max_valid_step_mm']:.1f} mm;"
                f" steps > 20 deg not in truth {r['valid_steps_over_20deg_not_in_truth']}; {err}"
            )
        corrupt = row["corrupt_rejected_fraction"]
        print(
            f"    ours: {row['n_switches']} switches; corrupt samples rejected"
            f" {'-' if corrupt is None else f'{corrupt:.3f}'};"
            f" frames valid away from dropouts {row['frames_valid_away_from_dropouts']:.3f}"
        )
        for target, ok in row["targets"].items():
            print(f"    target {target}: {'met' if ok else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--seeds", type=int, default=3, help="seeds per failure case")
    args = parser.parse_args(argv)
    config = FusionConfig()
    result = {
        "seed": args.seed,
        "minutes": args.minutes,
        "config": dataclasses.asdict(config),
        "sim": bench_sim(args.seed, args.minutes, config),
        "real": bench_real(config),
        "seeds": args.seeds,
        "failures": bench_failures(config, args.seeds),
    }
    _print(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

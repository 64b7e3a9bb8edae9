"""Simulator realism against real VIVE recordings: the figures ``docs/sim_realism.md`` cites.

    python benchmarks/sim_realism.py [--json PATH] [--seed 7] [--minutes 2]

Real data first: ``../shared/fixtures/vive_libsurvive`` (skipped with a note when absent).

1. **Still-device noise** (haagh: controller KN0 at ~246 Hz and tracker T20 at ~479 Hz, both lying
   still for 14 s) beside the simulator's static reference tracker at ``clean`` and ``human``
   (no glitches, same length): per axis, the standard deviation, the wander (std of the 1 s moving
   mean), the jitter (std of what the 1 s mean leaves), the 1/e correlation time of that jitter,
   the sample-to-sample step, and the slope of the position spectrum between 0.2 and 10 Hz (white
   noise: 0; a random walk: -2).
2. **Hand motion** (nan_crash: a hand-held VIVE Tracker 2.0 for 37 s; haagh: a hand-held Index
   controller KN1 for 14 s) beside the simulated gripper TCP at both levels (the true motion, for
   ``--minutes``): speed median and p90, the share of time still (< 2 cm/s), still spells longer
   than 0.1 s (median length and rate), and the speed at local speed minima (median; rest-to-rest
   minimum-jerk motion stops at every one, co-articulated human motion does not).

``clean`` is the trivial baseline beside every ``human`` figure. The JSON holds each figure per
source, and what each side did.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.signal import welch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
FIXTURES = ROOT.parent / "shared" / "fixtures" / "vive_libsurvive"
FS = 100.0  # everything is resampled to this rate first, so that all sources compare


def _uniform(t_s: np.ndarray, x: np.ndarray) -> np.ndarray:
    order = np.argsort(t_s, kind="stable")
    t_s, x = t_s[order], x[order]
    keep = np.r_[True, np.diff(t_s) > 0]
    t_s, x = t_s[keep], x[keep]
    grid = np.arange(t_s[0], t_s[-1], 1.0 / FS)
    return np.stack([np.interp(grid, t_s, x[:, i]) for i in range(x.shape[1])], axis=1)


def noise_figures(t_s: np.ndarray, p_m: np.ndarray, raw_step_m: np.ndarray) -> dict:
    x = _uniform(t_s, p_m)
    x = x - np.median(x, axis=0)
    w = int(FS)
    mean_1s = np.stack([np.convolve(x[:, i], np.ones(w) / w, mode="valid") for i in range(3)], 1)
    jitter = x[w // 2 : w // 2 + len(mean_1s)] - mean_1s
    lags = []
    for i in range(3):
        a = np.correlate(jitter[:, i], jitter[:, i], "full")[len(jitter) - 1 :]
        lags.append(float(np.argmax(a / a[0] < np.exp(-1)) / FS))
    slopes = []
    for i in range(3):
        f, power = welch(x[:, i], fs=FS, nperseg=min(512, len(x)))
        band = (f > 0.2) & (f < 10)
        slopes.append(float(np.polyfit(np.log10(f[band]), np.log10(power[band]), 1)[0]))
    mm = 1e3
    return {
        "std_mm": (x.std(0) * mm).round(4).tolist(),
        "wander_1s_std_mm": (mean_1s.std(0) * mm).round(4).tolist(),
        "jitter_std_mm": (jitter.std(0) * mm).round(4).tolist(),
        "jitter_corr_time_s": lags,
        "step_std_mm": (raw_step_m.std(0) * mm).round(4).tolist(),
        "psd_slope": np.round(slopes, 2).tolist(),
        "seconds": round(float(t_s.max() - t_s.min()), 2),
    }


def motion_figures(t_s: np.ndarray, p_m: np.ndarray) -> dict:
    x = _uniform(t_s, p_m)
    # 50 ms smoothing: below the bandwidth of hand motion, above tracker jitter.
    k = int(0.05 * FS)
    x = np.stack([np.convolve(x[:, i], np.ones(k) / k, mode="valid") for i in range(3)], 1)
    v = np.linalg.norm(np.diff(x, axis=0), axis=1) * FS
    still = v < 0.02
    spells, run = [], 0
    for s in still:
        if s:
            run += 1
        elif run:
            spells.append(run / FS)
            run = 0
    spells = [s for s in spells if s > 0.1]
    minima = np.flatnonzero((v[1:-1] < v[:-2]) & (v[1:-1] <= v[2:])) + 1
    # Minima of real moves only (a dip between two faster stretches), not the noise of stillness.
    peaks_around = [max(v[max(0, m - 50) : m].max(), 0) for m in minima]
    dips = [
        v[m]
        for m, left in zip(minima, peaks_around, strict=True)
        if left > 0.1 and v[m : m + 50].max() > 0.1
    ]
    seconds = len(v) / FS
    return {
        "speed_median_m_s": round(float(np.median(v)), 4),
        "speed_p90_m_s": round(float(np.percentile(v, 90)), 4),
        "still_fraction": round(float(still.mean()), 4),
        "still_spells_per_min": round(len(spells) / seconds * 60, 2),
        "still_spell_median_s": round(float(np.median(spells)), 3) if spells else None,
        "speed_at_minima_median_m_s": round(float(np.median(dips)), 4) if dips else None,
        "n_minima": len(dips),
        "seconds": round(seconds, 1),
    }


def _clean_track(log, max_jump_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions with the recording's jumps (glitches, fixtures/README.md) left out."""
    t = log.host_time_ns / 1e9
    p = log.T[:, :3, 3]
    med = np.stack([np.convolve(p[:, i], np.ones(9) / 9, mode="same") for i in range(3)], 1)
    ok = np.linalg.norm(p - med, axis=1) < max_jump_m
    return t[ok], p[ok]


def real_figures() -> dict:
    from umi_ingest.libsurvive import read_libsurvive

    if not FIXTURES.is_dir():
        return {"note": f"{FIXTURES} absent: no real figures"}
    haagh = read_libsurvive(FIXTURES / "haagh-tracking.rec.gz")
    crash = read_libsurvive(FIXTURES / "nan_crash_windows.rec.gz")
    out: dict = {"still": {}, "motion": {}}
    for name in ("replay_KN0", "replay_T20"):
        t, p = _clean_track(haagh[name])
        out["still"][f"haagh_{name.removeprefix('replay_')}"] = noise_figures(
            t, p, np.diff(p, axis=0)
        )
    out["motion"]["nan_crash_T20_handheld"] = motion_figures(*_clean_track(crash["T20"]))
    out["motion"]["haagh_KN1_handheld"] = motion_figures(*_clean_track(haagh["replay_KN1"]))
    return out


def simulated_figures(seed: int, minutes: float) -> dict:
    from umi_sim.human import make_human_script
    from umi_sim.scene import Scene
    from umi_sim.session import realism_rng, session_rngs
    from umi_sim.task import BRIEFS, make_script
    from umi_sim.trackers import (
        HUMAN_TRACKER_NOISE,
        TrackerNoise,
        WanderingError,
        poll_times,
        simulate_log,
    )

    out: dict = {}
    for level in ("clean", "human"):
        rng = np.random.default_rng([seed, 1])
        noise = HUMAN_TRACKER_NOISE if level == "human" else TrackerNoise()
        t = poll_times(14.0, noise, rng)
        error = None
        if level == "human":
            err_rng = realism_rng(seed, "err_static_reference")
            error = WanderingError.draw(err_rng).sample(t, err_rng)
        true_T = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
        log = simulate_log(t, true_T, 0, noise, rng, glitches=False, error=error)
        p = log.T_universe_tracker[:, :3, 3]
        still = noise_figures(t, p, np.diff(p, axis=0))
        motion = {}
        for task_id, brief in sorted(BRIEFS.items()):
            rngs = session_rngs(seed)
            positions = Scene.generate(seed, list(brief.objects)).object_positions
            make = make_human_script if level == "human" else make_script
            script = make(brief, positions, minutes * 60.0, rngs["task"])
            ts = np.arange(0.0, minutes * 60.0, 1.0 / 200.0)
            T, _ = script.right.sample(ts)
            motion[task_id] = motion_figures(ts, T[:, :3, 3])
        out[level] = {
            "still_static_reference": still,
            "motion_right_tcp": motion,
            "motion_right_tcp_median_over_tasks": {
                k: round(float(np.median([m[k] for m in motion.values() if m[k] is not None])), 4)
                for k in (
                    "speed_median_m_s",
                    "speed_p90_m_s",
                    "still_fraction",
                    "still_spells_per_min",
                    "still_spell_median_s",
                    "speed_at_minima_median_m_s",
                )
            },
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--minutes", type=float, default=2.0)
    args = parser.parse_args()
    figures = {
        "what": {
            "real": "libsurvive's own poses of the fixtures, jumps over 2 cm from a 9-sample "
            "running mean left out, resampled to 100 Hz",
            "simulated": f"seed {args.seed}: static reference log without glitches (14 s) and "
            f"the right TCP's true motion of every task brief ({args.minutes} min), per level",
        },
        "real": real_figures(),
        "simulated": simulated_figures(args.seed, args.minutes),
    }
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()

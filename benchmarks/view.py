"""umi view benchmark: seconds to log one minute of episode into an .rrd.

    python benchmarks/view.py --json out.json [--minutes 1] [--resolution 480x360] [--seed 29]

One simulated session (seed 29, task B012: not the tests' seed 13 / A038), ingested, then, measured
in the same run on the same episodes (these machines are noisy):
- ``log_s_per_episode_min``: ``viewer.save_rrd`` wall time over all episodes / episode minutes
  (target <= 6 s at 480x360);
- ``read_floor_s_per_episode_min``: only reading the same episodes (``read_episode`` plus the
  camera and quality pass the viewer makes), and ``ratio_to_read_floor``;
- ``mcap_convert_s_per_episode_min``: ``rerun mcap convert`` of the same files (Rerun's own MCAP
  loader, which writes no derived entities), and ``ratio_to_mcap_convert``;
- ``session_log_s_per_min``: ``save_rrd`` of the raw session folder per recorded minute.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.episode_read import read_episode  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402
from viewer.api import save_rrd  # noqa: E402
from viewer.episode import read_extras  # noqa: E402

RERUN = str(Path(sys.executable).parent / "rerun")


def best_of(n: int, fn) -> float:
    """The fastest of ``n`` runs: the least disturbed by the other jobs on the machine."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--resolution", default="480x360")
    ap.add_argument("--seed", type=int, default=29)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    w, h = (int(v) for v in args.resolution.split("x"))
    with tempfile.TemporaryDirectory(prefix="umi-view-bench-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        sim = simulate(
            root / "session",
            SimConfig(seed=args.seed, minutes=args.minutes, resolution=(w, h), task_id="B012"),
        )
        ingest_many([sim.session_dir], root / "episodes", IngestOptions())
        prep_s = time.perf_counter() - t0
        episodes = sorted((root / "episodes").glob("*.mcap"))
        eps = [read_episode(p) for p in episodes]
        frames = sum(e.n_frames for e in eps)
        # episode time: frame count / frame rate (30 Hz), as a viewer's timeline spans it
        ep_min = sum((e.t_ns[-1] - e.t_ns[0]) / 1e9 + 1 / 30 for e in eps) / 60.0
        out = root / "rrd"
        out.mkdir()

        def log_all():
            for p in episodes:
                save_rrd(p, out / f"{p.stem}.rrd")

        def read_all():
            for p in episodes:
                read_extras(read_episode(p))

        def convert_all():
            for p in episodes:
                subprocess.run(
                    [RERUN, "mcap", "convert", str(p), "-o", str(out / f"{p.stem}.conv.rrd")],
                    check=True,
                    capture_output=True,
                )

        log_s = best_of(args.repeats, log_all)
        read_s = best_of(args.repeats, read_all)
        conv_s = best_of(args.repeats, convert_all)
        sess_s = best_of(args.repeats, lambda: save_rrd(sim.session_dir, out / "session.rrd"))
        rrd_bytes = sum(f.stat().st_size for p in episodes for f in [out / f"{p.stem}.rrd"])
    result = {
        "log_s_per_episode_min": log_s / ep_min,
        "target_log_s_per_episode_min": 6.0,
        "read_floor_s_per_episode_min": read_s / ep_min,
        "ratio_to_read_floor": log_s / read_s,
        "mcap_convert_s_per_episode_min": conv_s / ep_min,
        "ratio_to_mcap_convert": log_s / conv_s,
        "session_log_s_per_min": sess_s / args.minutes,
        "episodes": len(episodes),
        "episode_frames": frames,
        "episode_minutes": ep_min,
        "rrd_mib_per_episode_min": rrd_bytes / 2**20 / ep_min,
        "resolution": [w, h],
        "seed": args.seed,
        "repeats": args.repeats,
        "prepare_s": prep_s,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

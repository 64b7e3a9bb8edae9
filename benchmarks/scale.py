"""Scale-out benchmark: the Ray executor against the local one, object storage against a
folder, and the driver's memory.

    python benchmarks/scale.py --json out.json [--sessions 6] [--jobs 2] [--repeat 3]
        [--minutes 0.1] [--resolution 160x120] [--rss-sessions 10 100]

Data: simulated sessions (``umi simulate``; the shared fixtures hold no raw sessions to ingest).

- ``ray_over_local``: wall time of ``umi ingest`` (``umi_ingest.run.ingest_many``) over the same
  ``--sessions`` sessions with ``--executor ray`` / with ``--executor local``, both ``--jobs``
  CPUs (Ray: a local Ray with ``num_cpus=jobs``, one CPU a task; local: ``jobs`` spawned
  processes), each into a fresh folder; the best of ``--repeat`` runs of each, alternating which
  goes first; ``..._runs`` the ratio of each pair, with its spread. The Ray is started once before
  the runs (as a cluster is up before a job joins it; ``ray_start_s`` is that start), its workers
  warm after the first run, while the local side starts its process pool in every run as the
  command does (``local_pool_start_s``: what that start costs, measured apart;
  ``ray_over_local_without_pool_start``: the best Ray run over the best local run less it);
  ``ray_over_local_cold``: the Ray run that starts and stops its own Ray (``--executor ray``
  without ``--ray-address``, one command on one machine) over the local run. Target: <= 1.1.
  ``outputs_identical``: the two sides wrote the same bytes (every file of the output folder).
- ``s3_over_local``: the same sessions ingested (one job) to ``s3://`` on moto's S3 server on
  127.0.0.1 over the same ingest to a folder, alternating; best over best, the per-pair ratios and
  what each side wrote beside it under ``storage`` (``benchmarks/scale_storage.py``, which also
  runs alone). Loopback: a real store's network time is not in it. Target: <= 1.2.
- ``driver_peak_rss_mb``: the driver process's peak RSS while it runs ``umi ingest`` of 10 vs 100
  sessions (sampled every 10 ms; its children not counted; ``added_mb``: above its RSS when the
  ingest began, after the imports), each in a fresh process, Ray joined at the
  benchmark's running cluster (``--ray-address``). The sessions are made cheap on purpose: copies of
  one small session whose videos are not videos, so every session is read, hashed, quarantined
  and recorded (quarantine record, sessions.parquet row) by the driver, but no decoding happens in
  the workers: what is measured is the driver's bookkeeping per session. ``growth_mb``: 100's peak
  minus 10's (``added_growth_mb``: the same of ``added_mb``). Target: no growth beyond noise.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.fairness import spread  # noqa: E402
from benchmarks.scale_storage import s3_over_local, start_s3_server  # noqa: E402
from schemas.executor import Executor, ExecutorOptions  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402


def _files(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _timed_ingest(sessions: list[Path], out: Path, executor: ExecutorOptions) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    outcomes = ingest_many(sessions, out, IngestOptions(), executor=executor)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "statuses": sorted(o.status for o in outcomes)}


def _import_ingest(_item: int, _report) -> int:
    """A pool task that does what a session task does first: import the ingest stage."""
    import umi_ingest.session  # noqa: F401

    return os.getpid()


def local_pool_start_s(jobs: int) -> float:
    """Seconds to spawn ``jobs`` processes that have imported the ingest stage (a local run's
    fixed cost, which the warm Ray side does not pay)."""
    t0 = time.perf_counter()
    with Executor(ExecutorOptions(jobs=jobs)) as pool:
        list(pool.map(_import_ingest, range(jobs)))
    return time.perf_counter() - t0


def cheap_sessions(template: Path, n: int, root: Path) -> list[Path]:
    """``n`` copies of ``template`` under their own session ids, the videos replaced by bytes that
    are no video: quarantined by design (see the module docstring)."""
    doc = json.loads((template / "session.json").read_text())
    out = []
    for i in range(n):
        d = root / f"q{i:04d}"
        shutil.copytree(template, d, ignore=shutil.ignore_patterns("ground_truth"))
        (d / "session.json").write_text(json.dumps({**doc, "session_id": f"cheap-{i:04d}"}))
        for video in d.glob("*.mp4"):
            video.write_bytes(b"not a video")
        out.append(d)
    return out


class PeakRss:
    """``with PeakRss() as p: ...``; then ``p.before`` and ``p.peak``: this process's RSS (bytes)
    when the block began and the most seen while it ran (sampled; ``ru_maxrss`` cannot tell a
    block's peak from the imports' before it)."""

    def __init__(self, every_s: float = 0.01):
        self.every_s, self.before, self.peak = every_s, 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        me = psutil.Process()
        while True:
            self.peak = max(self.peak, me.memory_info().rss)
            if self._stop.wait(self.every_s):
                return

    def __enter__(self) -> PeakRss:
        self.before = self.peak = psutil.Process().memory_info().rss
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()


def rss_child(args: argparse.Namespace) -> None:
    """One driver: ingest the cheap sessions under ``args.rss_child``; print its RSS."""
    sessions = sorted(p for p in Path(args.rss_child).iterdir() if p.is_dir())
    executor = ExecutorOptions(kind=args.executor, jobs=args.jobs, ray_address=args.ray_address)
    out = Path(tempfile.mkdtemp(prefix="umi-scale-rss-"))
    try:
        with PeakRss() as rss:
            outcomes = ingest_many(sessions, out, IngestOptions(), executor=executor)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    mb = 2**20
    print(
        json.dumps(
            {
                "sessions": len(sessions),
                "quarantined": sum(o.status == "quarantined" for o in outcomes),
                "rss_before_ingest_mb": rss.before / mb,
                "peak_rss_mb": rss.peak / mb,
                "added_mb": (rss.peak - rss.before) / mb,
                "process_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }
        )
    )


def driver_rss(template: Path, counts: list[int], jobs: int, gcs: str, root: Path) -> dict:
    result: dict = {}
    folders = {}
    for n in counts:
        folders[n] = root / f"rss{n}"
        cheap_sessions(template, n, folders[n])
    for kind in ("local", "ray"):
        runs = {}
        for n in counts:
            cmd = [sys.executable, __file__, "--rss-child", str(folders[n]), "--jobs", str(jobs)]
            cmd += ["--executor", kind] + (["--ray-address", gcs] if kind == "ray" else [])
            done = subprocess.run(cmd, check=True, capture_output=True, text=True)
            runs[str(n)] = json.loads(done.stdout.strip().splitlines()[-1])
        peaks = [runs[str(n)]["peak_rss_mb"] for n in counts]
        added = [runs[str(n)]["added_mb"] for n in counts]
        result[kind] = {
            "runs": runs,
            "growth_mb": peaks[-1] - peaks[0],
            "added_growth_mb": added[-1] - added[0],
            "ratio": peaks[-1] / peaks[0],
        }
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=0.1)
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--rss-sessions", type=int, nargs="+", default=[10, 100])
    # One driver of the RSS figure (run by this script itself).
    ap.add_argument("--rss-child", help=argparse.SUPPRESS)
    ap.add_argument("--executor", default="local", help=argparse.SUPPRESS)
    ap.add_argument("--ray-address", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rss_child:
        return rss_child(args)
    if args.json is None:
        ap.error("--json PATH is required")

    w, h = (int(v) for v in args.resolution.lower().split("x"))
    root = Path(tempfile.mkdtemp(prefix="umi-scale-"))
    try:
        sessions = [
            simulate(
                root / "in" / f"s{i:03d}",
                SimConfig(seed=100 + i, minutes=args.minutes, resolution=(w, h), task_id="A038"),
            ).session_dir
            for i in range(args.sessions)
        ]
        local = ExecutorOptions(kind="local", jobs=args.jobs)
        ray_opts = ExecutorOptions(kind="ray", jobs=args.jobs)

        # Cold: this Ray run starts and stops its own Ray, as one command on one machine does.
        cold = _timed_ingest(sessions, root / "cold", ray_opts)

        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # loopback, as the executor
        import ray

        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=args.jobs, include_dashboard=False)
        ray_start_s = time.perf_counter() - t0
        gcs = ray.get_runtime_context().gcs_address
        runs: dict[str, list[dict]] = {"local": [], "ray": []}
        for r in range(args.repeat):
            order = [("local", local), ("ray", ray_opts)]
            for name, opts in order if r % 2 == 0 else order[::-1]:
                runs[name].append(_timed_ingest(sessions, root / f"{name}{r}", opts))
        identical = _files(root / "local0") == _files(root / "ray0") == _files(root / "cold")
        pool_start = local_pool_start_s(args.jobs)
        best = {k: min(x["wall_s"] for x in v) for k, v in runs.items()}
        pairs = [
            rr["wall_s"] / ll["wall_s"] for ll, rr in zip(runs["local"], runs["ray"], strict=True)
        ]
        # The same sessions to -o s3://... on a local S3 server against -o FOLDER, alternately.
        proc, endpoint = start_s3_server()
        try:
            storage = s3_over_local(sessions, endpoint, root / "s3", args.repeat)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        rss = driver_rss(sessions[0], sorted(args.rss_sessions), args.jobs, gcs, root / "rss")
        ray.shutdown()
        median_local = spread(x["wall_s"] for x in runs["local"])["median"]
        result = {
            "data": f"{args.sessions} simulated sessions, {args.minutes} min each, {w}x{h}",
            "jobs": args.jobs,
            "ray_over_local": best["ray"] / best["local"],
            "ray_over_local_runs": spread(pairs),
            "ray_over_local_cold": cold["wall_s"] / median_local,
            # The warm Ray pays no pool start; the local side's, measured apart, taken off.
            "ray_over_local_without_pool_start": best["ray"] / (best["local"] - pool_start),
            "target_ray_over_local": 1.1,
            "wall_s": {k: spread(x["wall_s"] for x in v) for k, v in runs.items()},
            "best_wall_s": best,
            "ray_cold_wall_s": cold["wall_s"],
            "ray_start_s": ray_start_s,
            "local_pool_start_s": pool_start,
            "outputs_identical": identical,
            "statuses": {k: v[0]["statuses"] for k, v in runs.items()},
            "what_each_side_did": {
                "local": f"ingest_many(executor=local, jobs={args.jobs}): a spawned pool of "
                f"{args.jobs} processes, started in each run; one session a task",
                "ray": f"ingest_many(executor=ray, jobs={args.jobs}) on a local Ray with "
                f"num_cpus={args.jobs} started before the runs (workers warm after the first); "
                f"one session a task, num_cpus=1, window {2 * args.jobs}",
                "ray_cold": "the same, with the Ray started and stopped inside the run",
            },
            "s3_over_local": storage["s3_over_local"],
            "target_s3_over_local": 1.2,
            "storage": storage,
            "driver_peak_rss_mb": rss,
            "driver_rss_sessions": "copies of one session with unreadable videos: read, hashed, "
            "quarantined and recorded by the driver, no decoding (cheap by design)",
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

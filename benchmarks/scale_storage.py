"""Object-storage cost of ingest: the same sessions ingested to a folder and to a local S3 server.

    python benchmarks/scale_storage.py --json out.json [--sessions 2] [--minutes 0.25]
        [--resolution 640x480] [--repeat 3]

``s3_over_local`` (target <= 1.2): wall time of ``ingest_many`` writing to ``s3://`` on moto's S3
server (its own process on 127.0.0.1, ``python -m moto.server``) over the same call writing to a
local folder; same sessions, same options, one job each side, fresh output each run. The runs
alternate (local, s3, local, s3, ...) so both sides see the same machine load; the ratio of the
best runs is the figure, with the median ratio and the spread of each side beside it. The JSON
says what each side did (episodes, bytes and objects written). Inputs are simulated sessions
(``umi_sim``): the fixtures hold no raw session with video. ``s3_over_local`` measures the upload
path (scratch write, one PUT per object, catalog parts, merge) on loopback; a real store adds
network time that this does not measure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.storage import location  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_s3_server() -> tuple[subprocess.Popen, str]:
    """moto's standalone S3 server in its own process; its endpoint URL once it answers."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc, f"http://127.0.0.1:{port}"
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("moto server did not start")


def _spread(xs: list[float]) -> dict:
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs), "runs": xs}


def s3_over_local(sessions: list[Path], endpoint: str, scratch: Path, repeat: int = 3) -> dict:
    """Alternating runs of the same ingest to a folder and to ``s3://`` at ``endpoint``."""
    os.environ.update(
        AWS_ENDPOINT_URL=endpoint,
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench",
        AWS_DEFAULT_REGION="us-east-1",
        UMI_SCRATCH=str(scratch / "umi-scratch"),
    )
    bucket = "umi-bench"
    location(f"s3://{bucket}").fs.mkdir(bucket)
    options = IngestOptions()
    local_s: list[float] = []
    s3_s: list[float] = []
    local_done = s3_done = {}
    for r in range(repeat):
        folder = scratch / f"local-{r}"
        t = time.perf_counter()
        outcomes = ingest_many(sessions, folder, options)
        local_s.append(time.perf_counter() - t)
        files = [p for p in folder.rglob("*") if p.is_file()]
        local_done = {
            "statuses": sorted(o.status for o in outcomes),
            "files": len(files),
            "bytes": sum(p.stat().st_size for p in files),
        }
        shutil.rmtree(folder)
        url = f"s3://{bucket}/run-{r}"
        t = time.perf_counter()
        outcomes = ingest_many(sessions, url, options)
        s3_s.append(time.perf_counter() - t)
        held = location(url).listing()
        s3_done = {
            "statuses": sorted(o.status for o in outcomes),
            "objects": len(held),
            "bytes": sum(v.size for v in held.values()),
        }
    ratios = [s / loc for s, loc in zip(s3_s, local_s, strict=True)]
    return {
        "s3_over_local": min(s3_s) / min(local_s),
        "s3_over_local_median": statistics.median(ratios),
        "s3_over_local_runs": _spread(ratios),
        "target": 1.2,
        "local_s": _spread(local_s),
        "s3_s": _spread(s3_s),
        "per_session_s_local_best": min(local_s) / len(sessions),
        "local": {"what": "ingest_many(sessions, FOLDER), jobs=1", **local_done},
        "s3": {"what": "ingest_many(sessions, s3://...), jobs=1, moto server process", **s3_done},
        "sessions": len(sessions),
        "repeat": repeat,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--minutes", type=float, default=0.25)
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    w, h = (int(v) for v in args.resolution.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sessions = [
            simulate(
                root / f"s{i}",
                SimConfig(seed=100 + i, minutes=args.minutes, resolution=(w, h), task_id="F010"),
            ).session_dir
            for i in range(args.sessions)
        ]
        proc, endpoint = start_s3_server()
        try:
            result = s3_over_local(sessions, endpoint, root, args.repeat)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    result.update(minutes_per_session=args.minutes, resolution=args.resolution, inputs="umi_sim")
    text = json.dumps(result, indent=2)
    args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

"""Shard benchmark: writer speed against the image floor, loader speed against bare webdataset.

    python benchmarks/shard.py --json out.json [--minutes 1] [--seed 21] [--task B012]

On one simulated two-camera session (a seed and task the tests do not use), ingested, with labels
from its ground-truth steps, measured in the same run (these machines are noisy; best of
``--repeats``):

- ``write_floor_ratio``: samples/s of ``run_shard`` / samples/s of the floor: decoding the same
  frames (``iter_camera_frames``, both cameras), resizing to 384 x 384 and JPEG-encoding them
  (``shard.episode.encode_image``), nothing else (no episode read, actions, tar, hashing, stats);
- ``loader_ratio``: samples/s of ``shard.loader.make_train_dataset`` (resampled, shuffle buffer
  8192, batches of 32) in steady state (buffer full) / samples/s of a bare
  ``wds.WebDataset(urls).map(decode)`` over the same shards with the same decoder, both in this
  process, interleaved; ``loader_ratio_cold_start`` the same from a fresh loader (buffer filling);
- ``peak_rss_mb``: peak resident memory of a fresh process writing the shards of the largest
  single episode, and of all episodes; it must not grow with the number of episodes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the ground-truth labels helper of the shard tests

import webdataset as wds  # noqa: E402
from test_shard_support import write_truth_labels  # noqa: E402

from schemas import shard_format as S  # noqa: E402
from schemas.episode_read import iter_camera_frames, read_episode  # noqa: E402
from shard.episode import encode_image  # noqa: E402
from shard.loader import SampleDecoder, load_instructions, make_train_dataset, shard_urls  # noqa: E402
from shard.run import ShardOptions, run_shard  # noqa: E402
from umi_ingest.run import ingest_many  # noqa: E402
from umi_ingest.session import IngestOptions  # noqa: E402
from umi_sim.session import SimConfig, simulate  # noqa: E402

RSS_CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from shard.run import ShardOptions, run_shard
acc = run_shard(sys.argv[4:], sys.argv[3], ShardOptions(labels_dir=Path(sys.argv[2]), val_fraction=0))
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the forking (big) parent.
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(json.dumps({"peak_rss_mb": int(hwm) / 1024,
                  "samples": sum(acc.samples.values())}))
"""


def frames_written(shards_dir: Path) -> dict[str, list[int]]:
    """episode -> the frames that became samples, from the shards' member names."""
    frames: dict[str, list[int]] = {}
    for url in shard_urls(shards_dir):
        with tarfile.open(url) as tar:
            for name in tar.getnames():
                if name.endswith("." + S.META_EXT):
                    key = name.split(".", 1)[0]
                    episode, frame = key.rsplit("_", 1)
                    frames.setdefault(episode, []).append(int(frame))
    return frames


def floor(episodes: Path, frames: dict[str, list[int]], quality: int) -> float:
    """Seconds to decode, resize and JPEG-encode exactly those frames."""
    times = {e: read_episode(episodes / f"{e}.mcap").t_ns for e in frames}  # not timed
    t0 = time.perf_counter()
    for e, ks in frames.items():
        path = episodes / f"{e}.mcap"
        streams = [iter_camera_frames(path, s, times[e], ks) for s in S.IMAGE_SIDE_ORDER]
        for pair in zip(*streams, strict=True):
            encode_image(
                {s: img for s, (_, img) in zip(S.IMAGE_SIDE_ORDER, pair, strict=True)}, quality
            )
    return time.perf_counter() - t0


def _rate(it, n: int, per: int = 1) -> float:
    t0 = time.perf_counter()
    for _, _ in zip(it, range(n // per), strict=False):
        pass
    return (n // per) * per / (time.perf_counter() - t0)


def loader_rates(shards_dir: Path, n: int, repeats: int) -> dict:
    """Best-of-``repeats`` samples/s, A/B interleaved: bare webdataset, the loader from a cold
    start (its shuffle buffer filling: two raw reads per sample out), and the loader once warm
    (after 4200 samples, when the 8192-sample buffer is full and it reads one per sample out)."""
    decoder = SampleDecoder([load_instructions(shards_dir)])
    urls = shard_urls(shards_dir)
    bare, cold, warm = [], [], []
    for _ in range(repeats):
        ds = wds.WebDataset(urls, shardshuffle=False, repeat=True).map(decoder)
        bare.append(_rate(iter(ds), n))
        it = iter(make_train_dataset(shards_dir, batch_size=32, seed=0))
        cold.append(_rate(it, n, 32))
        _rate(it, 4200 - n, 32)  # fill the shuffle buffer
        warm.append(_rate(it, n, 32))
    return {"bare": max(bare), "cold": max(cold), "warm": max(warm)}


def peak_rss(labels: Path, out: Path, episodes: list[Path]) -> dict:
    cmd = [sys.executable, "-c", RSS_CHILD, str(ROOT), str(labels), str(out), *map(str, episodes)]
    result = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--task", default="B012")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--loader-samples", type=int, default=1024)
    ap.add_argument("--keep", type=Path, help="Keep the work folder here instead of a temp one.")
    args = ap.parse_args()

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="shard-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        session = work / "session"
        episodes = work / "episodes"
        labels = work / "labels"
        if not (episodes / "episodes.parquet").exists():
            print(f"simulating {args.minutes} min (seed {args.seed}, {args.task}) ...", flush=True)
            cfg = SimConfig(seed=args.seed, minutes=args.minutes, task_id=args.task)
            simulate(session, cfg)
            ingest_many([session], episodes, IngestOptions())
            write_truth_labels(session, episodes, labels)
        options = ShardOptions(labels_dir=labels, val_fraction=0, shard_samples=200)

        write_s, floor_s, n_samples = [], [], 0
        for r in range(args.repeats):
            out = work / f"shards{r}"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            acc = run_shard([episodes], out, options)
            write_s.append(time.perf_counter() - t0)
            n_samples = sum(acc.samples.values())
            floor_s.append(floor(episodes, frames_written(out), options.jpeg_quality))
            print(f"  write {write_s[-1]:.2f} s, floor {floor_s[-1]:.2f} s", flush=True)
        write_rate, floor_rate = n_samples / min(write_s), n_samples / min(floor_s)

        rates = loader_rates(work / "shards0", args.loader_samples, args.repeats)

        mcaps = sorted(episodes.glob("*.mcap"), key=lambda p: p.stat().st_size)
        one = peak_rss(labels, work / "rss1", [mcaps[-1]])
        every = peak_rss(labels, work / "rssN", mcaps)
        result = {
            "write_floor_ratio": write_rate / floor_rate,
            "write_samples_per_s": write_rate,
            "floor_samples_per_s": floor_rate,
            "loader_ratio": rates["warm"] / rates["bare"],
            "loader_ratio_cold_start": rates["cold"] / rates["bare"],
            "loader_samples_per_s": rates["warm"],
            "loader_cold_start_samples_per_s": rates["cold"],
            "bare_webdataset_samples_per_s": rates["bare"],
            "peak_rss_mb": {
                "1_episode": one["peak_rss_mb"],
                f"{len(mcaps)}_episodes": every["peak_rss_mb"],
                "growth": every["peak_rss_mb"] - one["peak_rss_mb"],
            },
            "samples": n_samples,
            "samples_rss_runs": {"1_episode": one["samples"], "all": every["samples"]},
            "episodes": len(mcaps),
            "config": {
                "seed": args.seed,
                "task": args.task,
                "minutes": args.minutes,
                "resolution": "480x360",
                "repeats": args.repeats,
                "jpeg_quality": options.jpeg_quality,
            },
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

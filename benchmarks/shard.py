"""Shard benchmark: writer speed against the image floor, loader speed against bare webdataset.

    python benchmarks/shard.py --json out.json [--minutes 1] [--seed 21] [--task B012]

On one simulated two-camera session (a seed and task the tests do not use), ingested, with labels
from its ground-truth steps, measured in the same run (these machines are noisy and shared: best
of ``--repeats`` / ``--loader-repeats``, the sides alternating and their order reversed every
other repeat, CPU time beside wall time):

- ``write_floor_ratio``: samples/s of ``run_shard`` / samples/s of the floor: decoding the same
  frames (``iter_camera_frames``, both cameras, each in its own thread as ``run_shard`` decodes
  them: ``shard/prefetch.py``, both starting at once; the floor's threads are written here, not
  taken from there), resizing to 384 x 384 with ``INTER_AREA`` and JPEG-encoding them
  (``shard.episode.encode_image``, in the main thread), nothing else (no episode read, actions,
  tar, hashing, fsync, stats);
  ``write_floor_cpu_ratio`` the same with CPU seconds (every thread of the process) in place of
  wall seconds: what the writer costs beyond the floor whatever the machine's load;
  ``write_floor_ratio_sequential`` against the floor decoding the cameras one after the other in
  one thread (this benchmark's floor before: it flatters the writer), and ``write_parallel_speedup``
  = threaded floor samples/s / sequential floor samples/s;
- ``loader_ratio``: samples/s of ``shard.loader.make_train_dataset`` (resampled, shuffle buffer
  8192, batches of 32, ``decode_threads`` 2) in steady state (buffer full) / samples/s of a bare
  ``wds.WebDataset(urls).repeat()`` over the same shards with the same decoder run in as many
  threads (``SampleDecoder.decode`` in a 2-thread pool, order kept, the text added in order), both
  in this process, each an endless stream measured in interleaved blocks of ``--loader-samples``
  (a stream that runs dry raises: it must not count as a fast one); ``loader_cpu_ratio`` the same
  with CPU ms per sample; ``loader_ratio_cold_start`` from a fresh loader (buffer filling);
  ``loader_ratio_single_thread`` against the bare one-thread decode (the baseline before), and
  ``loader_parallel_speedup`` = threaded bare / one-thread bare;
- ``*_spread``: min / median / max over the repeats (each ratio from one repeat's interleaved
  runs); ``floor_threads`` / ``measured_threads`` (and ``*_sequential``, ``*_single_thread``):
  camera, JPEG, planning or decode threads, where the resize and JPEG run, the codec's threading,
  OpenCV's thread count (``cv2.getNumThreads()``, the default, the same on both sides) and the most
  OS threads seen at once (FFmpeg's and OpenCV's workers included) on each side;
- ``peak_rss_mb``: peak resident memory of a fresh process writing the shards of the largest
  single episode, and of all episodes; it must not grow with the number of episodes.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Iterator
from itertools import islice
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the ground-truth labels helper of the shard tests

import cv2  # noqa: E402
import webdataset as wds  # noqa: E402
from test_shard_support import write_truth_labels  # noqa: E402

from benchmarks.fairness import Peak, PeakThreads, in_thread, ordered_map, peak_of, spread  # noqa: E402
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


DECODE_THREADS = 2  # make_train_dataset's default decode_threads


def cpu_s() -> float:
    """CPU seconds of this process so far, every thread (user + system)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def floor(
    episodes: Path, frames: dict[str, list[int]], quality: int, threaded: bool = True
) -> tuple[float, float, Peak]:
    """(seconds, CPU seconds, peak OS threads) to decode, resize and JPEG-encode exactly those
    frames; with ``threaded`` each camera's stream runs in its own thread (as ``run_shard``'s do),
    the resize and JPEG in this one."""
    times = {e: read_episode(episodes / f"{e}.mcap").t_ns for e in frames}  # not timed
    with PeakThreads() as peak:
        t0, c0 = time.perf_counter(), cpu_s()
        for e, ks in frames.items():
            path = episodes / f"{e}.mcap"
            streams = [iter_camera_frames(path, s, times[e], ks) for s in S.IMAGE_SIDE_ORDER]
            if threaded:
                streams = [in_thread(it) for it in streams]
            for pair in zip(*streams, strict=True):
                images = {s: img for s, (_, img) in zip(S.IMAGE_SIDE_ORDER, pair, strict=True)}
                encode_image(images, quality)
        seconds, cpu = time.perf_counter() - t0, cpu_s() - c0
    return seconds, cpu, (peak.peak, peak.added)


class Block:
    """One side's samples/s and CPU ms per sample over one block of ``n`` samples."""

    def __init__(self, it: Iterator, n: int, per: int = 1):
        with PeakThreads() as peak:
            t0, c0 = time.perf_counter(), cpu_s()
            got = sum(per for _ in islice(it, n // per))
            seconds, cpu = time.perf_counter() - t0, cpu_s() - c0
        if got < n // per * per:  # a stream that ran dry must not count as a fast one
            raise RuntimeError(f"the stream ended after {got} of {n} samples")
        self.rate, self.cpu_ms = got / seconds, 1e3 * cpu / got
        self.peak: Peak = (peak.peak, peak.added)


def loader_rates(shards_dir: Path, n: int, repeats: int) -> dict:
    """Per repeat, each side's block of ``n`` samples, the sides interleaved and their order
    reversed every other repeat (a machine that gets busier or quieter favours neither):

    - ``bare``: bare webdataset (``.repeat()``: endless, like the loader's resampled stream) with
      the loader's threaded decode; ``bare_single`` the same decoding in one thread;
    - ``warm``: the loader with its 8192-sample shuffle buffer full (one raw read per sample out);
    - ``cold``: a fresh loader's first ``n`` samples (the buffer filling: two raw reads per
      sample out), measured after the others.

    Every stream but ``cold`` is made once and runs on from block to block, so a block measures
    steady state, not start-up (pools, shard opening)."""
    decoder = SampleDecoder([load_instructions(shards_dir)])
    urls = shard_urls(shards_dir)

    def bare_stream(threads: int) -> Iterator:
        raw = iter(wds.WebDataset(urls, shardshuffle=False).repeat())
        # ThreadedDecode's work split: decode in the pool, the text in stream order.
        return map(decoder.add_text, ordered_map(decoder.decode, raw, threads))

    streams = {"bare": bare_stream(DECODE_THREADS), "bare_single": bare_stream(1)}
    warm = iter(make_train_dataset(shards_dir, batch_size=32, seed=0))
    for _ in islice(warm, 4200 // 32):  # fill the shuffle buffer
        pass
    for it in streams.values():  # its pool and first shards opened, as the loader's are
        for _ in islice(it, 256):
            pass
    blocks: dict[str, list[Block]] = {"bare": [], "bare_single": [], "warm": [], "cold": []}
    for r in range(repeats):
        order = ["bare", "warm", "bare_single"]
        for name in order if r % 2 == 0 else order[::-1]:
            it, per = (warm, 32) if name == "warm" else (streams[name], 1)
            blocks[name].append(Block(it, n, per))
    for _ in range(repeats):
        blocks["cold"].append(
            Block(iter(make_train_dataset(shards_dir, batch_size=32, seed=0)), n, 32)
        )
    return blocks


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
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loader-samples", type=int, default=2048)
    ap.add_argument("--loader-repeats", type=int, default=5)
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

        # seconds, CPU seconds and peak threads of each side, per repeat; the sides' order is
        # reversed every other repeat (the first run writes first: the floor needs its frames).
        runs: dict[str, list[tuple[float, float, Peak]]] = {"write": [], "floor": [], "seq": []}
        kept: dict[str, list[int]] = {}
        n_samples = 0
        for r in range(args.repeats):
            order = ["write", "floor", "seq"] if r % 2 == 0 else ["seq", "floor", "write"]
            for side in order:
                if side == "write":
                    out = work / f"shards{r}"
                    shutil.rmtree(out, ignore_errors=True)
                    with PeakThreads() as peak:
                        t0, c0 = time.perf_counter(), cpu_s()
                        acc = run_shard([episodes], out, options)
                        runs["write"].append(
                            (time.perf_counter() - t0, cpu_s() - c0, (peak.peak, peak.added))
                        )
                    n_samples = sum(acc.samples.values())
                    kept = frames_written(out)
                else:
                    runs[side].append(floor(episodes, kept, options.jpeg_quality, side == "floor"))
            w, f, q = (runs[k][-1] for k in ("write", "floor", "seq"))
            print(
                f"  write {w[0]:.2f} s ({w[1]:.2f} s CPU), floor {f[0]:.2f} s ({f[1]:.2f} s CPU,"
                f" cameras in threads), {q[0]:.2f} s ({q[1]:.2f} s CPU, one after the other)",
                flush=True,
            )
        write_s, floor_s, seq_s = ([x[0] for x in runs[k]] for k in ("write", "floor", "seq"))
        write_cpu, floor_cpu = ([x[1] for x in runs[k]] for k in ("write", "floor"))
        write_rate, floor_rate = n_samples / min(write_s), n_samples / min(floor_s)
        seq_rate = n_samples / min(seq_s)

        blocks = loader_rates(work / "shards0", args.loader_samples, args.loader_repeats)
        lr = {k: [b.rate for b in v] for k, v in blocks.items()}
        lc = {k: [b.cpu_ms for b in v] for k, v in blocks.items()}
        rates = {k: max(v) for k, v in lr.items()}
        cpu_ms = {k: min(v) for k, v in lc.items()}

        def lpeaks(*names: str) -> dict:
            return peak_of(b.peak for n in names for b in blocks[n])

        mcaps = sorted(episodes.glob("*.mcap"), key=lambda p: p.stat().st_size)
        one = peak_rss(labels, work / "rss1", [mcaps[-1]])
        every = peak_rss(labels, work / "rssN", mcaps)
        result = {
            "write_floor_ratio": write_rate / floor_rate,
            "write_floor_ratio_spread": spread(
                f / w for w, f in zip(write_s, floor_s, strict=True)
            ),
            "write_floor_cpu_ratio": min(floor_cpu) / min(write_cpu),
            "write_floor_cpu_ratio_spread": spread(
                f / w for w, f in zip(write_cpu, floor_cpu, strict=True)
            ),
            "write_samples_per_s": write_rate,
            "floor_samples_per_s": floor_rate,
            "write_cpu_ms_per_sample": 1e3 * min(write_cpu) / n_samples,
            "floor_cpu_ms_per_sample": 1e3 * min(floor_cpu) / n_samples,
            "loader_ratio": rates["warm"] / rates["bare"],
            "loader_ratio_spread": spread(
                w / b for w, b in zip(lr["warm"], lr["bare"], strict=True)
            ),
            "loader_cpu_ratio": cpu_ms["bare"] / cpu_ms["warm"],
            "loader_cpu_ratio_spread": spread(
                b / w for w, b in zip(lc["warm"], lc["bare"], strict=True)
            ),
            "loader_ratio_cold_start": rates["cold"] / rates["bare"],
            "loader_ratio_cold_start_spread": spread(
                c / b for c, b in zip(lr["cold"], lr["bare"], strict=True)
            ),
            "loader_samples_per_s": rates["warm"],
            "loader_cold_start_samples_per_s": rates["cold"],
            "bare_webdataset_samples_per_s": rates["bare"],
            "loader_cpu_ms_per_sample": cpu_ms["warm"],
            "bare_webdataset_cpu_ms_per_sample": cpu_ms["bare"],
            "write_floor_ratio_sequential": write_rate / seq_rate,
            "write_floor_ratio_sequential_spread": spread(
                q / w for w, q in zip(write_s, seq_s, strict=True)
            ),
            "write_parallel_speedup": floor_rate / seq_rate,
            "write_parallel_speedup_spread": spread(
                q / f for f, q in zip(floor_s, seq_s, strict=True)
            ),
            "floor_sequential_samples_per_s": seq_rate,
            "write_runs_s": write_s,
            "floor_runs_s": floor_s,
            "floor_sequential_runs_s": seq_s,
            "write_runs_cpu_s": write_cpu,
            "floor_runs_cpu_s": floor_cpu,
            "loader_ratio_single_thread": rates["warm"] / rates["bare_single"],
            "loader_parallel_speedup": rates["bare"] / rates["bare_single"],
            "loader_parallel_speedup_spread": spread(
                b / s for b, s in zip(lr["bare"], lr["bare_single"], strict=True)
            ),
            "bare_webdataset_single_thread_samples_per_s": rates["bare_single"],
            "loader_runs_samples_per_s": lr,
            "loader_runs_cpu_ms_per_sample": lc,
            "floor_threads": {
                "camera_threads": len(S.IMAGE_SIDE_ORDER),
                "camera_threads_start": "together, when the episode's streams are made",
                "h264_decoder": "iter_camera_frames: av.CodecContext h264, PyAV default threading",
                "resize": "cv2.resize INTER_AREA to 384x384, in the main thread",
                "jpeg": "shard.episode.encode_image, in the main thread",
                "cv2_threads": cv2.getNumThreads(),
                **peak_of(x[2] for x in runs["floor"]),
            },
            "floor_sequential_threads": {
                "camera_threads": 1,
                **peak_of(x[2] for x in runs["seq"]),
            },
            "measured_threads": {
                "camera_threads": len(S.IMAGE_SIDE_ORDER),
                "camera_threads_start": "together, when the episode's streams are made (same)",
                "h264_decoder": "iter_camera_frames (same)",
                "resize": "cv2.resize INTER_AREA to 384x384, in each camera's thread",
                "jpeg_threads": 1,
                "plan_threads": 1,
                "shard_close_threads": 1,
                "jobs": options.jobs,
                "cv2_threads": cv2.getNumThreads(),
                **peak_of(x[2] for x in runs["write"]),
            },
            "loader_floor_threads": {
                "decode_threads": DECODE_THREADS,
                "stream": "wds.WebDataset(urls, shardshuffle=False).repeat(), no shuffle, no batching",
                **lpeaks("bare"),
            },
            "loader_floor_single_thread_threads": {
                "decode_threads": 1,
                **lpeaks("bare_single"),
            },
            "loader_measured_threads": {
                "decode_threads": DECODE_THREADS,
                "stream": "make_train_dataset: resampled, shuffle 8192, batches of 32",
                **lpeaks("cold", "warm"),
            },
            "codec": {"camera_video": "h264", "sample_image": "jpeg"},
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
                "loader_repeats": args.loader_repeats,
                "loader_samples_per_block": args.loader_samples,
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

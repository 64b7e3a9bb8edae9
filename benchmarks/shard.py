"""Shard benchmark: writer speed against the image floor, loader speed against bare webdataset.

    python benchmarks/shard.py --json out.json [--minutes 1] [--seed 21] [--task B012]

On one simulated two-camera session (a seed and task the tests do not use), ingested, with labels
from its ground-truth steps, measured in the same run (these machines are noisy; best of
``--repeats``):

- ``write_floor_ratio``: samples/s of ``run_shard`` / samples/s of the floor: decoding the same
  frames (``iter_camera_frames``, both cameras, each in its own thread as ``run_shard`` decodes
  them: ``shard/prefetch.py``; the floor's threads are written here, not taken from there),
  resizing to 384 x 384 with ``INTER_AREA`` and JPEG-encoding them (``shard.episode.encode_image``),
  nothing else (no episode read, actions, tar, hashing, stats);
  ``write_floor_ratio_sequential`` against the floor decoding the cameras one after the other in
  one thread (this benchmark's floor before: it flatters the writer), and ``write_parallel_speedup``
  = threaded floor samples/s / sequential floor samples/s;
- ``loader_ratio``: samples/s of ``shard.loader.make_train_dataset`` (resampled, shuffle buffer
  8192, batches of 32, ``decode_threads`` 2) in steady state (buffer full) / samples/s of a bare
  ``wds.WebDataset(urls)`` over the same shards with the same decoder run in as many threads
  (``SampleDecoder.decode`` in a 2-thread pool, order kept, the text added in order), both in
  this process, interleaved; ``loader_ratio_cold_start`` the same from a fresh loader (buffer
  filling); ``loader_ratio_single_thread`` against the bare one-thread ``.map(decoder)`` (the
  baseline before), and ``loader_parallel_speedup`` = threaded bare / one-thread bare;
- ``*_spread``: min / median / max over the ``--repeats`` (each ratio from one repeat's
  interleaved runs); ``floor_threads`` / ``measured_threads`` (and ``*_sequential``,
  ``*_single_thread``): camera or decode threads, the codec's threading, and the most OS threads
  seen at once (FFmpeg's and OpenCV's workers included) on each side;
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


def floor(
    episodes: Path, frames: dict[str, list[int]], quality: int, threaded: bool = True
) -> tuple[float, Peak]:
    """(seconds, peak OS threads) to decode, resize and JPEG-encode exactly those frames; with
    ``threaded`` each camera's stream runs in its own thread (as ``run_shard``'s do)."""
    times = {e: read_episode(episodes / f"{e}.mcap").t_ns for e in frames}  # not timed
    with PeakThreads() as peak:
        t0 = time.perf_counter()
        for e, ks in frames.items():
            path = episodes / f"{e}.mcap"
            streams = [iter_camera_frames(path, s, times[e], ks) for s in S.IMAGE_SIDE_ORDER]
            if threaded:
                streams = [in_thread(it) for it in streams]
            for pair in zip(*streams, strict=True):
                images = {s: img for s, (_, img) in zip(S.IMAGE_SIDE_ORDER, pair, strict=True)}
                encode_image(images, quality)
        seconds = time.perf_counter() - t0
    return seconds, (peak.peak, peak.added)


def _rate(it, n: int, per: int = 1) -> tuple[float, Peak]:
    with PeakThreads() as peak:
        t0 = time.perf_counter()
        for _, _ in zip(it, range(n // per), strict=False):
            pass
        rate = (n // per) * per / (time.perf_counter() - t0)
    return rate, (peak.peak, peak.added)


def loader_rates(shards_dir: Path, n: int, repeats: int) -> dict:
    """Samples/s of each repeat, A/B interleaved: bare webdataset with the loader's threaded
    decode, bare webdataset decoding in one thread, the loader from a cold start (its shuffle
    buffer filling: two raw reads per sample out), and the loader once warm (after 4200 samples,
    when the 8192-sample buffer is full and it reads one per sample out); and the peak OS
    threads of each."""
    decoder = SampleDecoder([load_instructions(shards_dir)])
    urls = shard_urls(shards_dir)
    rates: dict[str, list[float]] = {"bare": [], "bare_single": [], "cold": [], "warm": []}
    peaks: dict[str, list[Peak]] = {k: [] for k in rates}

    def note(name: str, got: tuple[float, Peak]) -> None:
        rates[name].append(got[0])
        peaks[name].append(got[1])

    for _ in range(repeats):
        ds = wds.WebDataset(urls, shardshuffle=False, repeat=True)
        # ThreadedDecode's work split: decode in the pool, the text in stream order.
        threaded = ordered_map(decoder.decode, iter(ds), DECODE_THREADS)
        note("bare", _rate(map(decoder.add_text, threaded), n))
        threaded.close()  # its pool shut down before the next side runs
        ds = wds.WebDataset(urls, shardshuffle=False, repeat=True).map(decoder)
        note("bare_single", _rate(iter(ds), n))
        it = iter(make_train_dataset(shards_dir, batch_size=32, seed=0))
        note("cold", _rate(it, n, 32))
        _rate(it, 4200 - n, 32)  # fill the shuffle buffer
        note("warm", _rate(it, n, 32))
    return {"rates": rates, "peaks": peaks}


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

        write_s, floor_s, seq_s, n_samples = [], [], [], 0
        write_peaks, floor_peaks, seq_peaks = [], [], []
        for r in range(args.repeats):
            out = work / f"shards{r}"
            shutil.rmtree(out, ignore_errors=True)
            with PeakThreads() as peak:
                t0 = time.perf_counter()
                acc = run_shard([episodes], out, options)
                write_s.append(time.perf_counter() - t0)
            write_peaks.append((peak.peak, peak.added))
            n_samples = sum(acc.samples.values())
            kept = frames_written(out)
            for times, peaks, threaded in ((floor_s, floor_peaks, True), (seq_s, seq_peaks, False)):
                seconds, p = floor(episodes, kept, options.jpeg_quality, threaded)
                times.append(seconds)
                peaks.append(p)
            print(
                f"  write {write_s[-1]:.2f} s, floor {floor_s[-1]:.2f} s (cameras in threads),"
                f" {seq_s[-1]:.2f} s (one after the other)",
                flush=True,
            )
        write_rate, floor_rate = n_samples / min(write_s), n_samples / min(floor_s)
        seq_rate = n_samples / min(seq_s)

        loader = loader_rates(work / "shards0", args.loader_samples, args.repeats)
        lr, lp = loader["rates"], loader["peaks"]
        rates = {k: max(v) for k, v in lr.items()}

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
            "write_floor_ratio_spread": spread(
                f / w for w, f in zip(write_s, floor_s, strict=True)
            ),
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
            "loader_ratio_spread": spread(
                w / b for w, b in zip(lr["warm"], lr["bare"], strict=True)
            ),
            "loader_ratio_cold_start_spread": spread(
                c / b for c, b in zip(lr["cold"], lr["bare"], strict=True)
            ),
            "loader_ratio_single_thread": rates["warm"] / rates["bare_single"],
            "loader_parallel_speedup": rates["bare"] / rates["bare_single"],
            "loader_parallel_speedup_spread": spread(
                b / s for b, s in zip(lr["bare"], lr["bare_single"], strict=True)
            ),
            "bare_webdataset_single_thread_samples_per_s": rates["bare_single"],
            "loader_runs_samples_per_s": lr,
            "floor_threads": {
                "camera_threads": len(S.IMAGE_SIDE_ORDER),
                "h264_decoder": "iter_camera_frames: av.CodecContext h264, PyAV default threading",
                "resize": "cv2.resize INTER_AREA to 384x384",
                "cv2_threads": cv2.getNumThreads(),
                **peak_of(floor_peaks),
            },
            "floor_sequential_threads": {
                "camera_threads": 1,
                **peak_of(seq_peaks),
            },
            "measured_threads": {
                "camera_threads": len(S.IMAGE_SIDE_ORDER),
                "h264_decoder": "iter_camera_frames (same)",
                "jobs": options.jobs,
                "cv2_threads": cv2.getNumThreads(),
                **peak_of(write_peaks),
            },
            "loader_floor_threads": {
                "decode_threads": DECODE_THREADS,
                **peak_of(lp["bare"]),
            },
            "loader_floor_single_thread_threads": {
                "decode_threads": 1,
                **peak_of(lp["bare_single"]),
            },
            "loader_measured_threads": {
                "decode_threads": DECODE_THREADS,
                **peak_of(lp["cold"] + lp["warm"]),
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

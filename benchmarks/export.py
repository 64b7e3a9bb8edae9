"""Export benchmark: frames/s of each export against the floor of decoding the same video once.

    python benchmarks/export.py --json out.json [--minutes 1] [--seed 21] [--repeats 3] [--threads 1]

On one simulated two-camera session (a seed the tests do not use), ingested with H.264
passthrough, each episode labelled with one clip. Per repeat, interleaved on the same machine:

- ``floor``: one pass over each episode MCAP's video messages, every one decoded once with PyAV's
  H.264 decoder (one per camera, ``--threads`` FFmpeg threads, frames left in YUV: no colour
  conversion, nothing written); frames/s counts dataset frames (episode frames, both cameras
  together per frame).
- each export of :data:`EXPORTS` on the same episodes and the same ``--threads``, into a fresh
  folder; frames/s of the dataset frames it wrote.

``ratio`` = export frames/s / floor frames/s (the median over repeats of the per-repeat ratios),
with medians and min/max of each side. Passthrough (``lerobot_h264``) decodes a copied stream
only as far as LeRobot's image-statistics sample needs (each sampled frame from the keyframe
before it) and converts the sampled frames to RGB for the statistics, which the floor does not:
LeRobot's sample is every frame of an episode up to 100 frames and 100 frames up to about 500,
so on short episodes nearly every frame is decoded and most are converted, and passthrough sits
below 1.0 by that conversion (``frames_sampled`` says how many); on long episodes the sample
thins (n ** 0.75: 177 of 1000 frames) and more of the stream is copied undecoded
(``packets_not_decoded``), which this session's short episodes do not show. Encoding
(``lerobot_av1``) also pays the encoder, and ``umi_zarr`` decodes every frame of both cameras,
resizes it and pays UMI's JPEG XL encoder (``--threads`` worker threads). Another export adds
itself with :func:`register` (name -> function writing the dataset and returning the frames
written and what it did).

``lerobot_h264_passthrough_only`` repeats ``lerobot_h264`` and the floor on the episodes whose
streams can all be copied (a frame dropped mid-episode leaves a decode-only message that LeRobot's
gap-free frame grid cannot hold, so such a stream is re-encoded): passthrough's own cost.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import av  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from export.frames import decode_only_inside, video_packets  # noqa: E402
from export.lerobot import LeRobotOptions, export_lerobot  # noqa: E402
from export.umi_zarr import export_umi_zarr  # noqa: E402
from schemas import mcap_format as M  # noqa: E402
from schemas.episode_read import read_episode  # noqa: E402
from schemas.labels import LabelsDocument, save_labels  # noqa: E402
from schemas.versioning import LABELS  # noqa: E402

# name -> fn(episodes_dir, labels_dir, out_dir, threads) -> (frames written, what it did)
ExportFn = Callable[[Path, Path, Path, int], tuple[int, dict[str, Any]]]
EXPORTS: dict[str, ExportFn] = {}


def register(name: str, fn: ExportFn) -> None:
    """Add an export to the benchmark (the UMI zarr export registers itself here)."""
    EXPORTS[name] = fn


def _lerobot(codec: str) -> ExportFn:
    def run(episodes: Path, labels: Path, out: Path, threads: int) -> tuple[int, dict[str, Any]]:
        opts = LeRobotOptions(labels_dir=labels, video_codec=codec, threads=threads)
        s = export_lerobot([episodes], out, opts)
        did = {
            "what": f"umi export lerobot --video-codec {codec}: episode read (one pass over the "
            "MCAP, video included), state/action, data Parquet, stats (vectors; images: "
            "LeRobot's sample, decoded from the episode only as far as the sample needs where "
            "the stream is copied, whole where it is encoded), MP4s",
            "video": s.video,
            "frames_decoded": s.frames_decoded,
            "packets_not_decoded": s.packets_not_decoded,
            "frames_sampled": s.frames_sampled,
            "frames_encoded": s.frames_encoded,
            "packets_copied": s.packets_copied,
        }
        return s.frames, did

    return run


def _umi_zarr(episodes: Path, labels: Path, out: Path, threads: int) -> tuple[int, dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    s = export_umi_zarr([episodes], out / "dataset.zarr.zip", labels_dir=labels, jobs=threads)
    did = {
        "what": "umi export umi-zarr: episode read, every frame of both cameras decoded, cropped "
        "and resized to 224x224 (INTER_AREA), JPEG XL level 99 (UMI's setting), zarr 2 zip",
        "jobs": threads,
        "demonstrations": len(s.episode_ends),
    }
    return s.frames, did


register("lerobot_h264", _lerobot("h264"))
register("lerobot_av1", _lerobot("av1"))
register("umi_zarr", _umi_zarr)


def floor(episodes: list[Path], threads: int) -> tuple[int, int]:
    """(dataset frames, video messages decoded): one pass over each MCAP's video messages, every
    one decoded once (one decoder per camera); the frame count comes from the MCAP summary."""
    frames = decoded = 0
    for path in episodes:
        info = M.read_episode_info(path)
        poses = [M.topic(s, "tcp_pose") for s in M.SIDES if M.topic(s, "tcp_pose") in info.channels]
        frames += info.message_counts[poses[0]]
        topics = {M.topic(s, "video"): s for s in M.SIDES if M.topic(s, "video") in info.channels}
        codecs = {}
        for side in topics.values():
            codec = av.CodecContext.create("h264", "r")
            codec.thread_count = threads
            codec.thread_type = "AUTO"
            codecs[side] = codec
        with path.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, _, msg in reader.iter_decoded_messages(topics=list(topics)):
                decoded += len(codecs[topics[channel.topic]].decode(av.Packet(msg.data)))
        for codec in codecs.values():
            decoded += len(codec.decode(None))
    return frames, decoded


def write_labels(episodes: Path, labels: Path) -> None:
    labels.mkdir(parents=True, exist_ok=True)
    for path in sorted(episodes.glob("*.mcap")):
        ep = read_episode(path)
        clip = {
            "clip_id": "c0",
            "frame_start": 0,
            "frame_end": ep.n_frames,
            "task_id": ep.task_id or "A038",
            "instruction": ep.task_brief or "Do the task.",
        }
        doc = {
            "schema_version": LABELS,
            "episode_id": ep.episode_id,
            "frame_count": ep.n_frames,
            "source": {"session_id": ep.session_id, "episode_file": path.name},
            "clips": [clip],
            "steps": [],
        }
        save_labels(labels / f"{ep.episode_id}.labels.json", LabelsDocument.from_json(doc))


def passthrough_clean(episodes: list[Path]) -> list[Path]:
    """The episodes whose every camera stream LeRobot's layout lets us copy as it is: no
    decode-only message between two episode frames (a frame dropped mid-episode forces a re-encode,
    ``schemas/export_lerobot_v3.md``)."""
    clean = []
    for path in episodes:
        ep = read_episode(path, video=True)
        if not any(decode_only_inside(video_packets(ep, side)) for side in ep.video):
            clean.append(path)
    return clean


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="FFmpeg threads, both sides")
    ap.add_argument("--only", nargs="*", default=None, help="exports to run (default: all)")
    args = ap.parse_args()

    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    work = Path(tempfile.mkdtemp(prefix="bench_export_"))
    try:
        session = simulate(
            work / "session", SimConfig(seed=args.seed, minutes=args.minutes)
        ).session_dir
        ingest_many([session], work / "episodes", IngestOptions())
        write_labels(work / "episodes", work / "labels")
        episodes = sorted((work / "episodes").glob("*.mcap"))
        # The same export on the episodes it can pass through whole, against the floor on those.
        clean_dir = work / "episodes_passthrough"
        clean_dir.mkdir()
        clean = [shutil.copy2(p, clean_dir / p.name) for p in passthrough_clean(episodes)]
        clean_runs: dict[str, list[float]] = {"floor_fps": [], "fps": [], "ratio": []}
        names = args.only or list(EXPORTS)
        floor_fps: list[float] = []
        runs: dict[str, dict[str, list[float]]] = {n: {"fps": [], "ratio": []} for n in names}
        did: dict[str, Any] = {}
        frames = decoded = 0
        for r in range(args.repeats):
            t = time.perf_counter()
            frames, decoded = floor(episodes, args.threads)
            f_fps = frames / (time.perf_counter() - t)
            floor_fps.append(f_fps)
            for name in names:
                out = work / f"out_{name}_{r}"
                t = time.perf_counter()
                n, did[name] = EXPORTS[name](work / "episodes", work / "labels", out, args.threads)
                fps = n / (time.perf_counter() - t)
                runs[name]["fps"].append(fps)
                runs[name]["ratio"].append(fps / f_fps)
                shutil.rmtree(out, ignore_errors=True)
            if clean:
                t = time.perf_counter()
                n_clean, _ = floor([Path(p) for p in clean], args.threads)
                c_fps = n_clean / (time.perf_counter() - t)
                out = work / f"out_clean_{r}"
                t = time.perf_counter()
                n, _ = EXPORTS["lerobot_h264"](clean_dir, work / "labels", out, args.threads)
                fps = n / (time.perf_counter() - t)
                clean_runs["floor_fps"].append(c_fps)
                clean_runs["fps"].append(fps)
                clean_runs["ratio"].append(fps / c_fps)
                shutil.rmtree(out, ignore_errors=True)
        result = {
            "episodes": len(episodes),
            "frames": frames,
            "cameras": 2,
            "threads": args.threads,
            "repeats": args.repeats,
            "floor": {
                "what": "one pass over each MCAP's video messages, each decoded once by PyAV's "
                "H.264 decoder (one per camera, the export's threads), frames left in YUV; "
                "nothing else (frame count from the MCAP summary)",
                "video_messages_decoded": decoded,
                "frames_per_s": _spread(floor_fps),
            },
            "lerobot_h264_passthrough_only": {
                "what": "lerobot_h264 and the floor on the episodes whose camera streams are all "
                "copied (no decode-only message between episode frames)",
                "episodes": len(clean),
                "floor_frames_per_s": _spread(clean_runs["floor_fps"]) if clean else None,
                "frames_per_s": _spread(clean_runs["fps"]) if clean else None,
                "ratio": _spread(clean_runs["ratio"]) if clean else None,
            },
            "exports": {
                name: {
                    **did[name],
                    "frames_per_s": _spread(runs[name]["fps"]),
                    "ratio": _spread(runs[name]["ratio"]),
                }
                for name in names
            },
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

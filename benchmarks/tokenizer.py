"""Tokenizer benchmark: RVQ (depth prefixes) vs FAST (scale sweep) vs uniform binning (bins sweep).

    python benchmarks/tokenizer.py --json out.json [--png out.png] [--work DIR] [--quick]
        [--data motion|episodes] [--steps N] [--threads 1,2]

``--data motion`` (default): many minutes of the simulator's task scripts and motion model sampled
at 30 Hz without rendering video (``benchmarks/tokenizer_motion.py``; tens of thousands of chunks in
seconds), every clip an episode, with the fused poses' and widths' noise measured on ingested
sessions (the script's own poses are exact, which no recording is). ``--data episodes``: simulated
sessions rendered and ingested (the real pipeline path; slow, few chunks), cached under ``--work``.
Seeds and tasks unlike the tests'; split by episode (never by chunk); the RVQ tokenizer is trained
on the training episodes and every method is scored on the held-out ones. Speed: encode + decode of
the same held-out batch for RVQ and FAST (scale 10) at each of ``--threads``. Real motion: both,
trained on the simulator's motion, also encode chunks of the real VIVE recordings in
``../shared/fixtures/vive_libsurvive`` (fused by ingest's fusion; JSON ``real``), where present.
Prints the rate-distortion table and writes the JSON (``equal_error_token_ratio``, also by depth prefix,
``min_codebook_utilization``, ``rvq_decode_failures``, ``chunks_per_s`` and the rest) and a PNG
(matplotlib, Agg).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tokenizer.api import Tokenizer  # noqa: E402
from tokenizer.binning import UniformBinning  # noqa: E402
from tokenizer.config import TrainConfig  # noqa: E402
from tokenizer.evaluate import evaluate_rvq  # noqa: E402
from tokenizer.fast import FastTokenizer  # noqa: E402
from tokenizer.metrics import chunk_errors, summarize_errors  # noqa: E402
from tokenizer.sources import load_episodes  # noqa: E402
from tokenizer.train import train  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "vive_libsurvive"
# Real VIVE motion (not simulated: libsurvive's own pose solutions): a handheld tracker, and an
# Index controller swung far faster than a gripper moves (outside the training motion on purpose).
REAL = (("nan_crash_windows.rec.gz", "T20"), ("haagh-tracking.rec.gz", "replay_KN1"))
SESSIONS = [(201, "B012"), (202, "C021"), (203, "D007"), (204, "F010"), (205, "B012")]
TASKS = ("A038", "B012", "C021", "D007", "F010")


def motion_data(n_sessions: int, minutes: float):
    import importlib.util

    # Loaded by path: this file's name shadows the tokenizer package on sys.path[0].
    path = Path(__file__).with_name("tokenizer_motion.py")
    spec = importlib.util.spec_from_file_location("tokenizer_motion", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sessions = [(400 + i, TASKS[i % len(TASKS)]) for i in range(n_sessions)]
    return mod.motion_chunkset(sessions, minutes)


def episodes(work: Path, n: int, minutes: float) -> Path:
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    out = work / "episodes"
    for seed, task in SESSIONS[:n]:
        sess = work / f"session-{seed}-{task}"
        if not (sess / "session.json").exists():
            print(f"simulating seed {seed} task {task} ({minutes} min)", flush=True)
            simulate(sess, SimConfig(seed=seed, minutes=minutes, task_id=task))
        marker = work / f".ingested-{seed}"
        if not marker.exists():
            ingest_many([sess], out, IngestOptions())
            marker.write_text("ok")
    return out


def real_chunks() -> dict[str, np.ndarray]:
    """Right-arm chunks of real VIVE recordings, fused at 30 Hz frame times by ingest's fusion.

    Every run of valid frames longer than a chunk gives chunks; the left arm is absent (the
    identity, as in single-arm sessions) and the width constant. Empty without the fixtures.
    """
    from schemas.actions import CHUNK_STEPS, action_chunks
    from umi_ingest.fusion.fuse import clean_samples, fuse_tracker
    from umi_ingest.libsurvive import read_libsurvive

    out = {}
    for name, device in REAL:
        path = FIXTURES / name
        if not path.exists():
            continue
        t, T, trusted, _ = clean_samples(read_libsurvive(path)[device])
        fused = fuse_tracker(t, T, trusted, np.arange(t[0], t[-1], 33_333_333))
        edges = np.flatnonzero(np.diff(np.concatenate([[0], fused.valid.astype(int), [0]])))
        chunks = []
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a > CHUNK_STEPS:
                w = np.full(b - a, 0.05)
                starts = np.arange(b - a - CHUNK_STEPS)
                chunks.append(action_chunks(fused.T[a:b], w, None, None, starts))
        if chunks:
            out[f"{name}/{device}"] = np.concatenate(chunks).astype(np.float32)
    return out


def timed(fn, *args, repeat: int = 2):
    best, res = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, res


def crossing_tokens(curve: list[tuple[float, float]], err: float) -> float | None:
    """Tokens at which a (tokens, error) curve reaches ``err``, interpolated in log error."""
    pts = sorted(curve)
    for (t0, e0), (t1, e1) in zip(pts, pts[1:], strict=False):
        if (e0 - err) * (e1 - err) <= 0 and e0 != e1:
            w = (np.log(err) - np.log(e0)) / (np.log(e1) - np.log(e0))
            return float(t0 + w * (t1 - t0))
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/umi-bench-tokenizer"))
    ap.add_argument("--quick", action="store_true", help="2 short sessions, few training steps")
    ap.add_argument("--steps", type=int, help="RVQ training steps (default 1500, quick 300)")
    ap.add_argument("--train-threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--threads", default="1,2", help="torch threads for the timings, e.g. 1,2")
    ap.add_argument("--data", choices=("motion", "episodes"), default="motion")
    ap.add_argument("--batch", type=int, default=512, help="training batch size")
    ap.add_argument("--lr", type=float, default=TrainConfig.lr, help="peak learning rate")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (300 if args.quick else 1500)
    if args.data == "episodes":
        n_sess, minutes = (2, 0.5) if args.quick else (4, 1.0)
        data = load_episodes(episodes(args.work, n_sess, minutes), val_fraction=0.25)
    else:
        data = motion_data(*((5, 2.0) if args.quick else (10, 3.0)))
    train_chunks, val = data.train, data.val
    print(
        f"{len(data.episode_ids)} episodes: {len(train_chunks)} train / {len(val)} held-out chunks"
    )

    t0 = time.perf_counter()
    tcfg = TrainConfig(
        steps=steps,
        batch_size=args.batch,
        checkpoint_every=0,
        threads=args.train_threads,
        lr=args.lr,
        warmup_steps=min(100, steps // 10),
    )
    run_dir = args.work / f"rvq-{args.data}-{steps}-{args.batch}-{args.lr:g}"
    result = train(data, run_dir, train_cfg=tcfg, resume=True)
    train_s = time.perf_counter() - t0
    tok = Tokenizer.load(result.ckpt_dir)
    tok.batch_size = 1024
    rvq = evaluate_rvq(tok, val)
    rvq_train = evaluate_rvq(tok, train_chunks, depths=[tok.cfg.max_depth], random_strings=10)

    reps = max(1, -(-16384 // len(val)))
    bench = np.concatenate([val] * reps)[:16384]
    speed = {}
    for th in [int(x) for x in args.threads.split(",")]:
        torch.set_num_threads(th)
        enc_s, tokens = timed(tok.encode, bench, repeat=3)
        dec_s, _ = timed(tok.decode, tokens, repeat=3)
        speed[th] = {"rvq": len(bench) / (enc_s + dec_s), "encode_s": enc_s, "decode_s": dec_s}
    best_th = max(speed, key=lambda k: speed[k]["rvq"])
    rvq_cps = speed[best_th]["rvq"]
    enc_s, dec_s = speed[best_th]["encode_s"], speed[best_th]["decode_s"]

    rows = []
    for p in rvq["prefixes"]:
        rows.append({"method": "rvq", "param": f"depth {p['depth']}", **p, "failures": 0})

    real = real_chunks()
    real_rvq = {k: evaluate_rvq(tok, c, arms=("right",), random_strings=0) for k, c in real.items()}
    real_fast = {k: [] for k in real}  # (tokens, pos mm) per FAST scale, on the real chunks
    fast_curve = []
    fast_rows = []
    fast_cps = None
    for scale in (1, 2, 5, 10, 20, 50, 100, 200):
        vocab = 1024 if scale <= 10 else None
        try:
            fast = FastTokenizer.fit(train_chunks, scale=scale, vocab_size=vocab)
        except ValueError:
            fast = FastTokenizer.fit(train_chunks, scale=scale, vocab_size=None)
        toks = fast.encode(val)
        recon, failed = fast.decode(toks)
        ok = ~failed
        n_tok = float(np.mean([len(t) for t in toks]))
        errs = summarize_errors(chunk_errors(val[ok], recon[ok])) if ok.any() else {}
        rng = np.random.default_rng(0)
        rand = [rng.integers(0, fast.vocab_size, max(1, round(n_tok))).tolist() for _ in range(200)]
        _, rand_failed = fast.decode(rand)
        row = {
            "method": "fast",
            "param": f"scale {scale}",
            "tokens": n_tok,
            "vocab_size": fast.vocab_size,
            "bits": n_tok * float(np.log2(fast.vocab_size)),
            **errs,
            "failures": int(failed.sum()),
            "failure_rate": float(failed.mean()),
            "random_failure_rate": float(rand_failed.mean()),
        }
        fast_rows.append(row)
        for k, c in real.items():
            real_toks = fast.encode(c)
            rec, bad = fast.decode(real_toks)
            if (~bad).any():
                e = chunk_errors(c[~bad], rec[~bad], arms=("right",))["pos_mm"].mean()
                real_fast[k].append((float(np.mean([len(x) for x in real_toks])), float(e)))
        if errs:
            fast_curve.append((n_tok, errs["pos_mm_mean"], errs["rot_rad_mean"]))
        if scale == 10:  # the same batch as RVQ's timing
            for th in speed:
                torch.set_num_threads(th)
                e_s, ft = timed(fast.encode, bench, repeat=1)
                d_s, _ = timed(fast.decode, ft, repeat=1)
                speed[th]["fast"] = len(bench) / (e_s + d_s)
            fast_cps = speed[best_th]["fast"]
    rows += fast_rows

    for bins in (16, 32, 64, 128, 256):
        b = UniformBinning.fit(train_chunks, bins)
        recon = b.decode(b.encode(val), val.shape[1:])
        n_tok = val.shape[1] * val.shape[2]
        rows.append(
            {
                "method": "binning",
                "param": f"{bins} bins",
                "tokens": n_tok,
                "bits": n_tok * float(np.log2(bins)),
                **summarize_errors(chunk_errors(val, recon)),
                "failures": 0,
            }
        )

    by_depth = []  # FAST's tokens / RVQ's at every depth prefix (None: off FAST's measured curve)
    for p in rvq["prefixes"]:
        t = crossing_tokens([(t, e) for t, e, _ in fast_curve], p["pos_mm_mean"])
        by_depth.append(None if t is None else t / p["tokens"])
    full = rvq["prefixes"][-1]
    ratio = by_depth[-1]
    t_rot = crossing_tokens([(t, r) for t, _, r in fast_curve], full["rot_rad_mean"])
    ratio_rot = None if t_rot is None else t_rot / full["tokens"]
    by_depth = [None if r is None else round(r, 3) for r in by_depth]

    print(f"\n{'method':8} {'param':10} {'tokens':>7} {'bits':>7} {'pos mm':>8} {'p95':>8} "
          f"{'rot rad':>8} {'grip mm':>8} {'fail':>5}")  # fmt: skip
    for r in rows:
        print(
            f"{r['method']:8} {r['param']:10} {r['tokens']:7.1f} {r['bits']:7.0f} "
            f"{r.get('pos_mm_mean', float('nan')):8.2f} {r.get('pos_mm_p95', float('nan')):8.2f} "
            f"{r.get('rot_rad_mean', float('nan')):8.4f} {r.get('grip_mm_mean', float('nan')):8.2f} "
            f"{r['failures']:5d}"
        )
    real_report = {}
    for k, rv in real_rvq.items():
        by = [crossing_tokens(real_fast[k], p["pos_mm_mean"]) for p in rv["prefixes"]]
        real_report[k] = {
            "chunks": rv["num_chunks"],
            "rvq_pos_mm_by_depth": [round(p["pos_mm_mean"], 3) for p in rv["prefixes"]],
            "rvq_rot_rad": rv["prefixes"][-1]["rot_rad_mean"],
            "fast_tokens_pos_mm": [(round(t, 1), round(e, 3)) for t, e in real_fast[k]],
            "equal_error_token_ratio_by_depth": [
                None if t is None else round(t / p["tokens"], 3)
                for t, p in zip(by, rv["prefixes"], strict=True)
            ],
            "decode_failures": rv["decode_failures"],
        }
        print(f"\nreal {k} ({rv['num_chunks']} chunks, right arm): RVQ position mm by depth "
              f"{real_report[k]['rvq_pos_mm_by_depth']}; FAST (tokens, mm) "
              f"{real_report[k]['fast_tokens_pos_mm']}; ratio by depth "
              f"{real_report[k]['equal_error_token_ratio_by_depth']}")  # fmt: skip
    util = [round(lv["utilization"], 3) for lv in rvq["levels"]]
    print(f"\nRVQ levels utilisation (held-out): {util}")
    print(f"perplexity: {[round(lv['perplexity']) for lv in rvq['levels']]}")
    print(f"equal-error token ratio (position): {ratio}; (rotation): {ratio_rot}")
    print(f"position ratio by depth prefix: {by_depth}")
    for th, sp in speed.items():
        print(
            f"{th} thread(s), batch {len(bench)}: RVQ encode+decode {sp['rvq']:.0f} chunks/s; "
            f"FAST (scale 10) {sp.get('fast', float('nan')):.0f} chunks/s"
        )
    print(f"training: {steps} steps in {train_s:.0f} s; load average {os.getloadavg()[0]:.1f}")

    report = {
        "equal_error_token_ratio": ratio,
        "equal_error_token_ratio_rotation": ratio_rot,
        "equal_error_token_ratio_by_depth": by_depth,
        "min_codebook_utilization": rvq["min_utilization"],
        "min_codebook_utilization_train": rvq_train["min_utilization"],
        "rvq_decode_failures": rvq["decode_failures"],
        "rvq_random_decode_failures": rvq["random_decode_failures"],
        "chunks_per_s": rvq_cps,
        "chunks_per_s_threads": best_th,
        "fast_chunks_per_s": fast_cps,
        "speed_by_threads": {str(k): v for k, v in speed.items()},
        "timing_batch": int(len(bench)),
        "data": args.data,
        "encode_s_per_chunk": enc_s / len(bench),
        "decode_s_per_chunk": dec_s / len(bench),
        "rvq_levels": rvq["levels"],
        "real": real_report,
        "rvq_train_error": rvq_train["prefixes"][0],
        "rows": rows,
        "episodes": {"train": data.train_episodes, "val": data.val_episodes},
        "chunks": {"train": int(len(train_chunks)), "val": int(len(val))},
        "train_steps": steps,
        "train_seconds": train_s,
        "train_threads": args.train_threads,
        "rvq_train_prefixes": rvq_train["prefixes"],
        "load_average": os.getloadavg()[0],
        "quick": args.quick,
        "targets": {
            "equal_error_token_ratio": 3,
            "min_codebook_utilization": 0.95,
            "rvq_decode_failures": 0,
            "chunks_per_s": 20000,
        },
    }
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ax, key, label in ((axes[0], "pos_mm_mean", "position error (mm)"),
                               (axes[1], "rot_rad_mean", "rotation error (rad)")):  # fmt: skip
            for method, marker in (("rvq", "o-"), ("fast", "s-"), ("binning", "^-")):
                pts = [(r["tokens"], r[key]) for r in rows if r["method"] == method and key in r]
                if pts:
                    ax.plot(*zip(*pts, strict=True), marker, label=method)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("tokens per chunk")
            ax.set_ylabel(label)
            ax.legend()
            ax.grid(True, which="both", alpha=0.3)
        fig.suptitle("held-out episodes: error vs tokens")
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)


if __name__ == "__main__":
    main()

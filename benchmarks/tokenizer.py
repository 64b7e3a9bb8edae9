"""Tokenizer benchmark: RVQ (depth prefixes) vs FAST (scale sweep) vs uniform binning (bins sweep).

    python benchmarks/tokenizer.py --json out.json [--png out.png] [--work DIR] [--quick]
        [--data motion|episodes] [--steps N] [--fold-steps N] [--no-folds | --only-folds A038,..]
        [--augment 0.6,1,1.7] [--turns N] [--fast-scales 1,2,5,10] [--threads 1,2]

Training data (``--data motion``, default): many minutes of the simulator's task scripts and motion
model sampled at 30 Hz without rendering video (``benchmarks/tokenizer_motion.py``), every clip an
episode, with the fused poses' and widths' measured noise; ``--data episodes``: simulated sessions
rendered and ingested (slow, few chunks). ``--augment``: speed factors at which every training clip
is also replayed; ``--turns N``: N copies of every training clip with the tool frame turned by a
random rotation (held-out clips never are augmented). ``--only-folds`` runs those task folds alone
(one process per fold shares the machine's cores; their JSON holds ``task_folds.folds``). The RVQ
tokenizer, FAST (fitted per scale) and binning are fitted on the training episodes only.

Every test set gets the same block of figures (``block``): RVQ error by depth prefix, FAST at
``FAST_SCALES`` (dense near the crossings; vocabulary 1024 up to scale 10, sized to fit above, so
bits are reported beside tokens), binning at ``BINS``, the trivial baseline (hold still: every step
at the current pose, widths at the trained means), the equal-error ratio (FAST's tokens at RVQ's
position error over RVQ's tokens, by depth) and the same in bits, rotation (FAST's rotation error at
RVQ's 27 tokens over RVQ's: ``rotation_ratio`` > 1 when RVQ is better), codebook utilisation, and
out-of-range figures (fraction of chunks outside the training bounds, RVQ's error inside and outside,
clamped as ``encode`` does and kept unclamped, and by band of excursion past the trained limits:
what the 5 % margin of ``schemas.action_bounds`` rests on). A FAST chunk that fails to decode
counts at the trivial baseline's error (``decoded_only`` holds the errors without them).

Printed in this order (JSON keys in brackets):
1. Real motion [``real``]: the real VIVE tracks of ``../shared/fixtures/vive_libsurvive`` (fused by
   ingest's fusion), never seen in training. Both arms are real motion: the left arm is the same
   track ``LEFT_OFFSET_FRAMES`` later; the widths are held at the trained mean widths (no real
   gripper in these recordings). [``real.tracks.<name>``, ``real.equal_error_token_ratio_min``,
   ``real.pos_mm_mean`` (over all real chunks), ``real.rotation_ratio_min``]
2. Simulator clips held out [``sim_heldout``; the top-level keys ``equal_error_token_ratio``,
   ``min_codebook_utilization``, ``rvq_decode_failures`` ... are these].
3. Held-out tasks [``task_folds``]: train on four task briefs, test on the fifth, for each of the
   five; ``task_folds.equal_error_token_ratio_min`` is the worst fold.
4. Speed: encode + decode of the same held-out batch for RVQ and FAST (scale 10) at each of
   ``--threads`` [``chunks_per_s``].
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

from schemas.actions import ARMS  # noqa: E402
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
LEFT_OFFSET_FRAMES = 150  # 5 s at 30 Hz: the real left arm is the same track this much later
SESSIONS = [(201, "B012"), (202, "C021"), (203, "D007"), (204, "F010"), (205, "B012")]
TASKS = ("A038", "B012", "C021", "D007", "F010")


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


def _fused_runs(name: str, device: str) -> list[np.ndarray]:
    """Runs of valid 30 Hz fused poses ``(n, 4, 4)`` of one real device (ingest's fusion)."""
    from umi_ingest.fusion.fuse import clean_samples, fuse_tracker
    from umi_ingest.libsurvive import read_libsurvive

    t, T, trusted, _ = clean_samples(read_libsurvive(FIXTURES / name)[device])
    fused = fuse_tracker(t, T, trusted, np.arange(t[0], t[-1], 33_333_333))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], fused.valid.astype(int), [0]])))
    return [fused.T[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def real_chunks(widths_m: tuple[float, float]) -> dict[str, np.ndarray]:
    """Bimanual chunks of real VIVE recordings: both arms real motion, widths held.

    A recording has one moving device, so the left arm is the same real track ``LEFT_OFFSET_S``
    later (the right arm's frames ``[0, n - h)`` paired with the left's ``[h, n)`` of every valid
    run; runs shorter than ``h`` + a chunk give the offset ``n // 2``). There is no real gripper,
    so each arm's width is held at ``widths_m`` (the trained mean width of that arm): inside the
    training bounds by construction, so that out-of-range figures are about the motion alone.
    Empty without the fixtures.
    """
    from schemas.actions import CHUNK_STEPS, action_chunks

    out = {}
    for name, device in REAL:
        if not (FIXTURES / name).exists():
            continue
        chunks = []
        for run in _fused_runs(name, device):
            n = len(run)
            h = LEFT_OFFSET_FRAMES if n > LEFT_OFFSET_FRAMES + CHUNK_STEPS + 1 else n // 2
            m = n - h
            if m <= CHUNK_STEPS:
                continue
            right, left = run[:m], run[h:]
            wr, wl = np.full(m, widths_m[0]), np.full(m, widths_m[1])
            chunks.append(action_chunks(right, wr, left, wl, np.arange(m - CHUNK_STEPS)))
        if chunks:
            key = f"{name.removesuffix('.rec.gz')}-{device.removeprefix('replay_')}"
            out[key] = np.concatenate(chunks).astype(np.float32)
    return out


def hold_chunks(like: np.ndarray, widths_m: tuple[float, float]) -> np.ndarray:
    """The trivial baseline: every step at the current pose, widths at the trained means."""
    from schemas.actions import ABSENT_ARM_STEP, GRIPPER_DIMS

    out = np.broadcast_to(np.tile(ABSENT_ARM_STEP, 2), like.shape).astype(np.float32)
    out[..., GRIPPER_DIMS[0]], out[..., GRIPPER_DIMS[1]] = widths_m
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


FAST_SCALES = (1, 2, 3, 4, 5, 7, 10, 14, 20, 28, 40, 50, 70, 100, 200)  # dense near the crossings
FOLD_FAST_SCALES = (2, 3, 4, 5, 7, 10, 14, 20, 28, 40, 70)
BINS = (16, 32, 64, 128, 256)
# Bands of a chunk's excursion past the trained [min, max] (fraction of the dim's range): the
# first is inside; RANGE_MARGIN_FRACTION (0.05) closes the second (the per-chunk bound).
EXCESS_BANDS = (0.0, 0.05, 0.25, np.inf)


def fit_fast(train_chunks: np.ndarray, scales) -> list[FastTokenizer]:
    out = []
    for scale in scales:
        vocab = 1024 if scale <= 10 else None  # above 10 the DCT integers need more than 1024
        try:
            out.append(FastTokenizer.fit(train_chunks, scale=scale, vocab_size=vocab))
        except ValueError:
            out.append(FastTokenizer.fit(train_chunks, scale=scale, vocab_size=None))
    return out


def _errs(true, pred, arms) -> dict:
    e = summarize_errors(chunk_errors(true, pred, arms))
    e.pop("pos_mm_by_step")
    return e


def _interp(curve: list[tuple[float, float]], x: float) -> float | None:
    """A (tokens, error) curve's error at ``x`` tokens, interpolated in log error."""
    pts = sorted(curve)
    for (t0, e0), (t1, e1) in zip(pts, pts[1:], strict=False):
        if t0 <= x <= t1 and e0 > 0 and e1 > 0:
            w = (x - t0) / (t1 - t0) if t1 > t0 else 0.0
            return float(np.exp(np.log(e0) + w * (np.log(e1) - np.log(e0))))
    return None


def _ratio(x: float | None, y: float) -> float | None:
    return None if x is None else round(x / y, 3)


def block(tok, fasts, bins, test, arms, widths_m, random_strings=1000) -> dict:
    """Every figure of one test set: RVQ by depth, FAST and binning sweeps, the trivial
    baseline, equal-error ratios (tokens and bits), rotation at RVQ's budget, range figures."""
    rvq = evaluate_rvq(tok, test, arms=arms, random_strings=random_strings)
    hold = _errs(test, hold_chunks(test, widths_m), arms)
    # Out-of-range chunks both ways: clamped (what encode does) and kept (encoded unclamped).
    enc = tok.encode_checked(test, "clamp")
    kept = tok.encode_checked(test, "keep")
    pos_clamp = chunk_errors(test, tok.decode(enc.tokens), arms)["pos_mm"].mean(axis=(1, 2))
    pos_keep = chunk_errors(test, tok.decode(kept.tokens), arms)["pos_mm"].mean(axis=(1, 2))
    ex = enc.range.excess

    def band(label: str, sel: np.ndarray) -> dict:
        some = bool(sel.any())
        return {
            "band": label,
            "chunks": int(sel.sum()),
            "pos_mm_clamped": float(pos_clamp[sel].mean()) if some else None,
            "pos_mm_kept": float(pos_keep[sel].mean()) if some else None,
        }

    bands = [band("inside [min, max]", ex == 0)]
    for lo, hi in zip(EXCESS_BANDS, EXCESS_BANDS[1:], strict=False):
        bands.append(band(f"past by {lo:g}-{hi:g} of range", (ex > lo) & (ex <= hi)))
    inr = enc.in_range
    rows = [{"method": "rvq", "param": f"depth {p['depth']}", **p, "failures": 0}
            for p in rvq["prefixes"]]  # fmt: skip
    for p in rows:
        p.pop("pos_mm_by_step", None)
    fast_rows = []
    for fast in fasts:
        toks = fast.encode(test)
        recon, failed = fast.decode(toks)
        n_tok = float(np.mean([len(t) for t in toks]))
        decoded = _errs(test[~failed], recon[~failed], arms) if (~failed).any() else {}
        # A chunk that fails to decode counts at the trivial baseline's error (it decodes to
        # nothing; a policy would have to hold still): FAST's headline figures include it.
        recon[failed] = hold_chunks(recon[failed], widths_m)
        rng = np.random.default_rng(0)
        rand = [rng.integers(0, fast.vocab_size, max(1, round(n_tok))).tolist() for _ in range(200)]
        fast_rows.append({
            "method": "fast", "param": f"scale {fast.scale:g}", "tokens": n_tok,
            "vocab_size": fast.vocab_size, "bits": n_tok * float(np.log2(fast.vocab_size)),
            **_errs(test, recon, arms), "failures": int(failed.sum()),
            "failure_rate": float(failed.mean()),
            "decoded_only": {k: v for k, v in decoded.items() if k.endswith("_mean")},
            "random_failure_rate": float(fast.decode(rand)[1].mean()),
        })  # fmt: skip
    bin_rows = []
    for b in bins:
        recon = b.decode(b.encode(test), test.shape[1:])
        n_tok = test.shape[1] * test.shape[2]
        bin_rows.append({"method": "binning", "param": f"{b.bins} bins", "tokens": n_tok,
                         "bits": n_tok * float(np.log2(b.bins)), **_errs(test, recon, arms),
                         "failures": 0})  # fmt: skip
    pos_curve = [(r["tokens"], r["pos_mm_mean"]) for r in fast_rows]
    bits_curve = [(r["bits"], r["pos_mm_mean"]) for r in fast_rows]
    rot_curve = [(r["tokens"], r["rot_rad_mean"]) for r in fast_rows]
    by_depth = [_ratio(crossing_tokens(pos_curve, p["pos_mm_mean"]), p["tokens"])
                for p in rvq["prefixes"]]  # fmt: skip
    bits_by_depth = [_ratio(crossing_tokens(bits_curve, p["pos_mm_mean"]), p["bits"])
                     for p in rvq["prefixes"]]  # fmt: skip
    full = rvq["prefixes"][-1]
    fast_rot_at = _interp(rot_curve, full["tokens"])
    rot_bound = False
    if fast_rot_at is None and rot_curve and full["tokens"] < min(t for t, _ in rot_curve):
        # FAST cannot go as low as RVQ's budget: its error there is at least that of its
        # coarsest scale, so the ratio is a lower bound (rotation_ratio_is_bound)
        fast_rot_at = min(rot_curve)[1]
        rot_bound = True
    return {
        "chunks": int(len(test)),
        "arms": list(arms),
        "equal_error_token_ratio": by_depth[-1],
        "equal_error_token_ratio_by_depth": by_depth,
        "equal_error_bits_ratio": bits_by_depth[-1],
        "equal_error_bits_ratio_by_depth": bits_by_depth,
        "equal_error_token_ratio_rotation": _ratio(
            crossing_tokens(rot_curve, full["rot_rad_mean"]), full["tokens"]
        ),
        # FAST's rotation error at RVQ's full budget over RVQ's: above 1, RVQ is better
        "rotation_ratio": _ratio(fast_rot_at, full["rot_rad_mean"]),
        "fast_rot_rad_at_rvq_tokens": fast_rot_at,
        "rotation_ratio_is_bound": rot_bound,
        "pos_mm_mean": full["pos_mm_mean"],
        "pos_mm_p95": full["pos_mm_p95"],
        "rot_rad_mean": full["rot_rad_mean"],
        "grip_mm_mean": full["grip_mm_mean"],
        "trivial_hold": hold,
        "out_of_range_fraction": enc.fraction_out,
        "out_of_range_by_dim": {k: v for k, v in enc.range.by_dim().items() if v},
        "pos_mm_in_range": float(pos_clamp[inr].mean()) if inr.any() else None,
        "pos_mm_out_of_range_clamped": float(pos_clamp[~inr].mean()) if (~inr).any() else None,
        "pos_mm_out_of_range_kept": float(pos_keep[~inr].mean()) if (~inr).any() else None,
        "pos_mm_by_excess": bands,
        "min_codebook_utilization": rvq["min_utilization"],
        "levels_utilization": [round(lv["utilization"], 3) for lv in rvq["levels"]],
        "rvq_decode_failures": rvq["decode_failures"],
        "rows": rows + fast_rows + bin_rows,
    }


def print_block(title: str, b: dict) -> None:
    print(f"\n== {title}: {b['chunks']} chunks, arms {'+'.join(b['arms'])} ==")
    print(f"{'method':8} {'param':10} {'tokens':>7} {'bits':>7} {'pos mm':>8} {'p95':>8} "
          f"{'rot rad':>8} {'grip mm':>8} {'fail':>5}")  # fmt: skip
    hold = {"method": "trivial", "param": "hold", "tokens": 0.0, "bits": 0.0, **b["trivial_hold"],
            "failures": 0}  # fmt: skip
    for r in [*b["rows"], hold]:
        print(
            f"{r['method']:8} {r['param']:10} {r['tokens']:7.1f} {r['bits']:7.0f} "
            f"{r.get('pos_mm_mean', float('nan')):8.2f} {r.get('pos_mm_p95', float('nan')):8.2f} "
            f"{r.get('rot_rad_mean', float('nan')):8.4f} {r.get('grip_mm_mean', float('nan')):8.2f} "
            f"{r['failures']:5d}"
        )
    print(f"equal-error ratio (position): tokens {b['equal_error_token_ratio']}, bits "
          f"{b['equal_error_bits_ratio']}; by depth: tokens {b['equal_error_token_ratio_by_depth']}"
          f", bits {b['equal_error_bits_ratio_by_depth']}")  # fmt: skip
    bound = " (at least: its coarsest scale)" if b["rotation_ratio_is_bound"] else ""
    print(
        f"rotation: RVQ {b['rot_rad_mean']:.4f} rad at full depth; FAST at the same tokens "
        f"{b['fast_rot_rad_at_rvq_tokens']}{bound}"
        f"; FAST/RVQ {b['rotation_ratio']}; equal-error token "
        f"ratio {b['equal_error_token_ratio_rotation']}"
    )
    print(f"out of range: {100 * b['out_of_range_fraction']:.1f} % {b['out_of_range_by_dim']}; "
          f"RVQ pos mm in range {b['pos_mm_in_range']}, out (clamped) "
          f"{b['pos_mm_out_of_range_clamped']}, out (kept) {b['pos_mm_out_of_range_kept']}")  # fmt: skip
    for band in b["pos_mm_by_excess"]:
        print(f"  {band['band']:28} {band['chunks']:6d} chunks: clamped {band['pos_mm_clamped']}, "
              f"kept {band['pos_mm_kept']}")  # fmt: skip
    print(f"utilisation by level: {b['levels_utilization']}; decode failures "
          f"{b['rvq_decode_failures']}")  # fmt: skip


def train_rvq(data, run_dir: Path, args, steps: int):
    tcfg = TrainConfig(
        steps=steps,
        batch_size=args.batch,
        checkpoint_every=0,
        threads=args.train_threads,
        lr=args.lr,
        warmup_steps=min(100, steps // 10),
    )
    result = train(data, run_dir, train_cfg=tcfg, resume=True)
    tok = Tokenizer.load(result.ckpt_dir)
    tok.batch_size = 1024
    return tok


def run_folds(tasks, sessions, minutes, clips, tag, args, fold_steps, after=None) -> dict:
    """Held-out-task folds: train on the other tasks' clips, score on every clip of ``task``."""
    motion = _motion_module()
    folds = {}
    for task in tasks:
        fdata = motion.motion_chunkset(sessions, minutes, clips=clips, held_out_task=task)
        ftok = train_rvq(fdata, args.work / f"rvq-{tag}-fold{task}-{fold_steps}", args, fold_steps)
        ftrain = fdata.train
        fb = block(ftok, fit_fast(ftrain, FOLD_FAST_SCALES), [UniformBinning.fit(ftrain, 64)],
                   fdata.val, ARMS, _widths(ftok.stats), 0)  # fmt: skip
        folds[task] = fb
        print(f"fold: held-out task {task} ({fb['chunks']} chunks): RVQ pos "
              f"{fb['pos_mm_mean']:.2f} mm, ratio tokens {fb['equal_error_token_ratio']} bits "
              f"{fb['equal_error_bits_ratio']}, rotation ratio {fb['rotation_ratio']}, "
              f"out of range {100 * fb['out_of_range_fraction']:.1f} %, min util "
              f"{fb['min_codebook_utilization']:.3f}", flush=True)  # fmt: skip
        if after is not None:
            after(folds)
    return folds


def _widths(stats) -> tuple[float, float]:
    from schemas.actions import GRIPPER_DIMS

    return float(stats.action.mean[GRIPPER_DIMS[0]]), float(stats.action.mean[GRIPPER_DIMS[1]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/umi-bench-tokenizer"))
    ap.add_argument("--quick", action="store_true", help="2 short sessions, few training steps")
    ap.add_argument("--steps", type=int, help="RVQ training steps (default 1500, quick 300)")
    ap.add_argument("--fold-steps", type=int, help="training steps per task fold (default --steps)")
    ap.add_argument("--no-folds", action="store_true", help="skip the held-out-task folds")
    ap.add_argument("--only-folds", help="only these held-out-task folds (e.g. D007,F010)")
    ap.add_argument(
        "--augment", default="1", help="speed factors of the training clips, e.g. 0.6,1,1.7"
    )
    ap.add_argument(
        "--turns", type=int, default=0, help="copies of every training clip, tool frame turned"
    )
    ap.add_argument("--fast-scales", help="FAST scales, e.g. 1,2,5,10 (default FAST_SCALES)")
    ap.add_argument("--train-threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--threads", default="1,2", help="torch threads for the timings, e.g. 1,2")
    ap.add_argument("--data", choices=("motion", "episodes"), default="motion")
    ap.add_argument("--batch", type=int, default=512, help="training batch size")
    ap.add_argument("--lr", type=float, default=TrainConfig.lr, help="peak learning rate")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.train_threads)
    steps = args.steps or (300 if args.quick else 1500)
    fold_steps = args.fold_steps or steps
    speeds = tuple(float(x) for x in args.augment.split(","))
    motion = _motion_module()
    n_sess, minutes = (5, 2.0) if args.quick else (10, 3.0)
    sessions = [(400 + i, TASKS[i % len(TASKS)]) for i in range(n_sess)]
    clips = None
    if args.data == "episodes":
        n_ep, ep_min = (2, 0.5) if args.quick else (4, 1.0)
        data = load_episodes(episodes(args.work, n_ep, ep_min), val_fraction=0.25)
    else:
        clips = motion.motion_clips(sessions, minutes, speeds, args.turns)
        data = motion.motion_chunkset(sessions, minutes, clips=clips)
    train_chunks, val = data.train, data.val
    print(
        f"{len(data.episode_ids)} episodes: {len(train_chunks)} train / {len(val)} held-out chunks"
        f" (training speeds {speeds}, turned copies {args.turns})"
    )
    aug = "" if speeds == (1.0,) else "-aug" + "_".join(f"{x:g}" for x in speeds)
    aug += f"-turns{args.turns}" if args.turns else ""
    tag = f"{args.data}{aug}-{steps}-{args.batch}-{args.lr:g}"
    if args.only_folds:  # a slice of the folds alone, e.g. in a second process
        done = run_folds(args.only_folds.split(","), sessions, minutes, clips, tag, args,
                         fold_steps)  # fmt: skip
        args.json.write_text(json.dumps({"task_folds": {"folds": done}}, indent=2) + "\n")
        return
    t0 = time.perf_counter()
    tok = train_rvq(data, args.work / f"rvq-{tag}", args, steps)
    train_s = time.perf_counter() - t0
    widths = _widths(tok.stats)

    t0 = time.perf_counter()
    scales = (
        tuple(float(x) for x in args.fast_scales.split(",")) if args.fast_scales else FAST_SCALES
    )
    fasts = fit_fast(train_chunks, scales)
    bins = [UniformBinning.fit(train_chunks, n) for n in BINS]
    fit_s = time.perf_counter() - t0

    # Real motion first: the headline. Both arms carry real motion (real_chunks).
    real = real_chunks(widths)
    real_blocks = {k: block(tok, fasts, bins, c, ARMS, widths, 0)
                   for k, c in real.items()}  # fmt: skip
    for k, b in real_blocks.items():
        print_block(f"REAL {k} (not seen in training)", b)
    sim = block(tok, fasts, bins, val, ARMS, widths)
    print_block("SIMULATOR held-out clips", sim)
    rvq_train = evaluate_rvq(tok, train_chunks, depths=[tok.cfg.max_depth], random_strings=10)
    sim_full = evaluate_rvq(tok, val)

    folds: dict[str, dict] = {}

    def partial(done: dict | None = None) -> None:
        # Written after every stage, so that a run cut short still leaves its figures.
        doc = {"partial": True, "real": {"tracks": real_blocks}, "sim_heldout": sim,
               "task_folds": {"folds": done or folds}, "train_steps": steps,
               "fold_steps": fold_steps}  # fmt: skip
        args.json.write_text(json.dumps(doc, indent=2) + "\n")

    partial()
    if args.data == "motion" and not args.no_folds:
        folds.update(run_folds(TASKS, sessions, minutes, clips, tag, args, fold_steps, partial))

    reps = max(1, -(-16384 // len(val)))
    bench = np.concatenate([val] * reps)[:16384]
    speed = {}
    fast10 = fasts[scales.index(10)]
    for th in [int(x) for x in args.threads.split(",")]:
        torch.set_num_threads(th)
        enc_s, tokens = timed(tok.encode, bench, repeat=3)
        dec_s, _ = timed(tok.decode, tokens, repeat=3)
        e_s, ft = timed(fast10.encode, bench, repeat=1)
        d_s, _ = timed(fast10.decode, ft, repeat=1)
        speed[th] = {"rvq": len(bench) / (enc_s + dec_s), "encode_s": enc_s, "decode_s": dec_s,
                     "fast": len(bench) / (e_s + d_s)}  # fmt: skip
    best_th = max(speed, key=lambda k: speed[k]["rvq"])
    enc_s, dec_s = speed[best_th]["encode_s"], speed[best_th]["decode_s"]

    def _min(values):
        vals = list(values)
        return None if not vals or any(v is None for v in vals) else min(vals)

    real_all = np.concatenate(list(real.values())) if real else None
    real_pos = (
        float(np.average([b["pos_mm_mean"] for b in real_blocks.values()],
                         weights=[b["chunks"] for b in real_blocks.values()]))
        if real_blocks else None
    )  # fmt: skip

    def over(blocks: dict, key: str):
        return _min(b[key] for b in blocks.values()) if blocks else None

    real_report = {
        "tracks": real_blocks,
        "equal_error_token_ratio_min": over(real_blocks, "equal_error_token_ratio"),
        "equal_error_bits_ratio_min": over(real_blocks, "equal_error_bits_ratio"),
        "rotation_ratio_min": over(real_blocks, "rotation_ratio"),
        "pos_mm_mean": real_pos,
        "pos_mm_mean_over_sim": None if real_pos is None else real_pos / sim["pos_mm_mean"],
        "chunks": 0 if real_all is None else int(len(real_all)),
        "left_arm": f"the same real track {LEFT_OFFSET_FRAMES} frames later",
        "widths": f"held at the trained mean widths {widths}",
    }  # fmt: skip
    fold_report = {
        "folds": folds,
        "equal_error_token_ratio_min": over(folds, "equal_error_token_ratio"),
        "equal_error_bits_ratio_min": over(folds, "equal_error_bits_ratio"),
        "worst_fold": (
            min(folds, key=lambda k: folds[k]["equal_error_token_ratio"] or 0.0) if folds else None
        ),
        "pos_mm_mean_max": max(f["pos_mm_mean"] for f in folds.values()) if folds else None,
        "train_steps": fold_steps,
        "realism": "the simulator's motion today (no 'human' level yet)",
    }  # fmt: skip
    print(f"\nSUMMARY real: ratio min {real_report['equal_error_token_ratio_min']} (bits "
          f"{real_report['equal_error_bits_ratio_min']}), pos {real_pos} mm = "
          f"{real_report['pos_mm_mean_over_sim']} x sim held-out {sim['pos_mm_mean']:.3f} mm, "
          f"rotation ratio min {real_report['rotation_ratio_min']}")  # fmt: skip
    print(f"SUMMARY task folds: ratio min {fold_report['equal_error_token_ratio_min']} (worst "
          f"{fold_report['worst_fold']}), bits {fold_report['equal_error_bits_ratio_min']}")  # fmt: skip
    print(f"SUMMARY sim held-out: ratio {sim['equal_error_token_ratio']} (bits "
          f"{sim['equal_error_bits_ratio']}), min utilisation {sim_full['min_utilization']:.3f}, "
          f"decode failures {sim_full['decode_failures']}, random "
          f"{sim_full['random_decode_failures']}")  # fmt: skip
    for th, sp in speed.items():
        print(
            f"{th} thread(s), batch {len(bench)}: RVQ encode+decode {sp['rvq']:.0f} chunks/s; "
            f"FAST (scale 10) {sp['fast']:.0f} chunks/s"
        )
    print(f"training: {steps} steps in {train_s:.0f} s; FAST/binning fits {fit_s:.0f} s; "
          f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip

    report = {
        "equal_error_token_ratio": sim["equal_error_token_ratio"],
        "equal_error_token_ratio_rotation": sim["equal_error_token_ratio_rotation"],
        "equal_error_token_ratio_by_depth": sim["equal_error_token_ratio_by_depth"],
        "equal_error_bits_ratio": sim["equal_error_bits_ratio"],
        "min_codebook_utilization": sim_full["min_utilization"],
        "min_codebook_utilization_train": rvq_train["min_utilization"],
        "rvq_decode_failures": sim_full["decode_failures"],
        "rvq_random_decode_failures": sim_full["random_decode_failures"],
        "chunks_per_s": speed[best_th]["rvq"],
        "chunks_per_s_threads": best_th,
        "fast_chunks_per_s": speed[best_th]["fast"],
        "speed_by_threads": {str(k): v for k, v in speed.items()},
        "timing_batch": int(len(bench)),
        "data": args.data,
        "train_speeds": list(speeds),
        "train_turns": args.turns,
        "encode_s_per_chunk": enc_s / len(bench),
        "decode_s_per_chunk": dec_s / len(bench),
        "rvq_levels": sim_full["levels"],
        "real": real_report,
        "sim_heldout": sim,
        "task_folds": fold_report,
        "rvq_train_error": rvq_train["prefixes"][0],
        "rows": sim["rows"],
        "episodes": {"train": data.train_episodes, "val": data.val_episodes},
        "chunks": {"train": int(len(train_chunks)), "val": int(len(val))},
        "train_steps": steps,
        "train_seconds": train_s,
        "train_threads": args.train_threads,
        "load_average": os.getloadavg()[0],
        "quick": args.quick,
        "fast_failures_counted_as": "the trivial hold baseline's error (decoded_only beside it)",
        "targets": {
            "real.equal_error_token_ratio_min": 2,
            "real.equal_error_token_ratio_min_goal": 3,
            "real.pos_mm_mean_over_sim": 3,
            "task_folds.equal_error_token_ratio_min": 2.5,
            "real.rotation_ratio_min": 1,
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

        blocks = [("simulator held-out", sim), *((f"real {k}", b) for k, b in real_blocks.items())]
        fig, axes = plt.subplots(2, len(blocks), figsize=(5 * len(blocks), 8), squeeze=False)
        for col, (title, b) in enumerate(blocks):
            for row, (key, label) in enumerate((("pos_mm_mean", "position error (mm)"),
                                                ("rot_rad_mean", "rotation error (rad)"))):  # fmt: skip
                ax = axes[row][col]
                for method, marker in (("rvq", "o-"), ("fast", "s-"), ("binning", "^-")):
                    pts = [(r["tokens"], r[key]) for r in b["rows"] if r["method"] == method]
                    if pts:
                        ax.plot(*zip(*pts, strict=True), marker, label=method)
                ax.axhline(b["trivial_hold"][key], color="grey", ls=":", label="hold")
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.set_xlabel("tokens per chunk")
                ax.set_ylabel(label)
                ax.set_title(title)
                ax.legend()
                ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)


def _motion_module():
    import importlib.util

    # Loaded by path: this file's name shadows the tokenizer package on sys.path[0].
    path = Path(__file__).with_name("tokenizer_motion.py")
    spec = importlib.util.spec_from_file_location("tokenizer_motion", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


if __name__ == "__main__":
    main()

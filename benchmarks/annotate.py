"""Benchmark of ``annotate``: rule-based labels against simulated ground truth, and augmentation.

For each realism level (``--levels``; ``human`` first, the level the targets are for, then
``clean``), simulates (as ``umi simulate`` does: at ``human`` the extrinsics are what ``umi
calibrate`` finds) and ingests one short session per (seed, task) below (none is a test's seed),
labels every episode with ``annotate.pipeline.label_folder`` (tasks + steps + augment, into a fresh
folder) and scores it (``benchmarks/annotate_metrics.py``): ``levels.<level>.{clip_iou,
boundary_f1 (+-5 frames), primitive_acc, hand_acc}``, and beside each the trivial baseline scored the
same way on the same episodes, ``levels.<level>.baselines.<figure>`` (what each did is in
``baselines_did``): the whole START..STOP episode as one clip; steps split only where a gripper
starts or stops opening or closing; every frame the level's most common truth primitive; every frame
the hand that moves faster. Over every augmented label (both levels): ``min_variants_per_label``
(distinct rewrites + simplified of the worst label) and ``duplicate_variants`` (pairs within a
label, or with its sentence, that are exact or near duplicates by ``annotate.textsim``).
``--with-faults`` also labels sessions with injected faults and reports that nothing crashed.

Language (``--language-only`` runs just this part; ``--no-language`` skips it while developing):
near-duplicate detection on the labelled set
``tests/data/instruction_paraphrases.tsv`` (LIBERO instructions of ``../shared/fixtures`` grouped by
task, plus written paraphrases; precision, recall, merges across tasks, for the lexical and the
semantic matcher; the same on the held-out paraphrase sets 1-4, each scored once and then
examined while the rules were reworked, and on set 5, written blind after them: the held-out
figure) and
de-duplication with each group's texts split in halves (train / test); diversity of the variants
over a grid of labels (every primitive x hand x 3 objects): ``distinct_1`` / ``distinct_2``
(distinct word uni- / bigrams over all n-grams of a label's variants, averaged over labels) and
``mean_similarity_to_sentence`` (embedding cosine of each variant to the label's sentence: near 1
is no variety, low is meaning drift), for the grammar and, with ``--llm`` (``UMI_LLM_BASE_URL``,
``UMI_LLM_MODEL``), for the LLM backend.

    .venv/bin/python benchmarks/annotate.py --json out/annotate.json [--data DIR] [--with-faults]
    .venv/bin/python benchmarks/annotate.py --json out/lang.json --language-only [--llm]

Targets at ``human``: clip IoU >= 0.85, boundary F1 >= 0.8, primitive and hand accuracy >= 0.85,
each at least 0.1 above its trivial baseline; ``clean`` beside it, on the previous benchmark's
sessions, should not regress much. >= 19 variants per label; 0 duplicates; near-duplicate recall
>= 0.9 at precision >= 0.95 with 0 merges across tasks.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# This script's own folder would shadow the ``annotate`` package with this file: drop it.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "benchmarks"]
sys.path.insert(0, str(ROOT))
_spec = importlib.util.spec_from_file_location(
    "annotate_metrics", ROOT / "benchmarks" / "annotate_metrics.py"
)
_metrics = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_metrics)
Scorer, load_truth = _metrics.Scorer, _metrics.load_truth

from annotate.pipeline import label_folder  # noqa: E402
from annotate.textsim import near_duplicate, normalize  # noqa: E402
from schemas.episode_read import read_episode  # noqa: E402
from schemas.labels import LabelsDocument, load_labels  # noqa: E402

# One session per (seed, task). ``human`` has more seeds than before (its figures vary more);
# ``clean`` keeps the previous benchmark's six sessions at its resolution, so its figures compare
# one to one with the labeller's before this level existed.
SESSIONS = [
    (31, "A038"), (32, "B012"), (33, "C021"), (34, "D007"), (37, "F010"), (36, "B012"),
    (56, "A038"), (53, "C021"), (54, "D007"), (57, "F010"),
]  # fmt: skip
LEVELS = {  # level: (sessions, resolution); human first: the level the targets are for
    "human": (SESSIONS, (320, 240)),
    "clean": (SESSIONS[:6], (480, 360)),
}
FAULTY = [(41, "A038", ("tag_occlusion", "long_tracking_loss")), (42, "D007", ("universe_shift",))]
MINUTES = 0.8
TARGETS = {"clip_iou": 0.85, "boundary_f1": 0.8, "primitive_acc": 0.85, "hand_acc": 0.85}
MARGIN = 0.1  # at human level each figure must beat its trivial baseline by this much


def _session(data: Path, seed: int, task: str, level: str, faults=()) -> tuple[Path, Path]:
    resolution = LEVELS[level][1]
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig

    try:  # at human, extrinsics from umi calibrate on the rig's calibration recording
        from umi.wiring import simulate_session as simulate
    except ImportError:  # a tree from before realism levels
        from umi_sim.session import simulate

    name = f"{level}_s{seed}_{task}" + "".join(f"_{f}" for f in faults)
    session, episodes = data / name / "session", data / name / "episodes"
    if not (episodes / "episodes.parquet").exists():
        if not session.exists():
            cfg = SimConfig(
                seed=seed, minutes=MINUTES, task_id=task, faults=faults, resolution=resolution
            )
            simulate(session, _with_realism(cfg, level))
        ingest_many([session], episodes, IngestOptions())
    return session, episodes


def _with_realism(cfg, level: str):
    from dataclasses import fields, replace

    if "realism" in {f.name for f in fields(cfg)}:
        return replace(cfg, realism=level)
    if level != "clean":
        raise SystemExit("this umi_sim has no realism levels; run with --levels clean")
    return cfg


def _variant_stats(doc: LabelsDocument) -> tuple[int, int]:
    worst, dups = 10**9, 0
    for s in doc.steps:
        v = [*s.variants.rewrites, *s.variants.simplified]
        worst = min(worst, len({normalize(t) for t in v}))
        dups += sum(
            normalize(a) == normalize(b) or near_duplicate(a, b)
            for a, b in itertools.combinations([*v, s.sentence], 2)
        )
    return worst, dups


LIBERO = ROOT.parent / "shared" / "fixtures" / "instructions" / "libero_task_instructions.tsv"
GRID_OBJECTS = ("red cup", "plate", "unknown")


def _distinct(texts: list[str], n: int) -> float:
    grams = [
        tuple(w[i : i + n])
        for w in (normalize(t).split() for t in texts)
        for i in range(len(w) - n + 1)
    ]
    return len(set(grams)) / len(grams) if grams else 0.0


def _diversity(labels: list[tuple[dict, dict]], emb) -> dict:
    """labels: (step, variants) pairs."""
    d1, d2, sims, worst, dups = [], [], [], 10**9, 0
    if emb is not None:  # one batched pass
        emb.encode(
            [t for st, v in labels for t in (st["sentence"], *v["rewrites"], *v["simplified"])]
        )
    for st, v in labels:
        every = [*v["rewrites"], *v["simplified"]]
        d1.append(_distinct(every, 1))
        d2.append(_distinct(every, 2))
        worst = min(worst, len({normalize(t) for t in every}))
        dups += sum(
            normalize(a) == normalize(b) or near_duplicate(a, b)
            for a, b in itertools.combinations([*every, st["sentence"]], 2)
        )
        if emb is not None:
            sims += [emb.cosine(st["sentence"], t) for t in every]
    out = {
        "labels": len(labels),
        "distinct_1": round(sum(d1) / len(d1), 4),
        "distinct_2": round(sum(d2) / len(d2), 4),
        "min_variants_per_label": worst,
        "duplicate_variants": dups,
    }
    if sims:
        out["mean_similarity_to_sentence"] = round(sum(sims) / len(sims), 4)
        out["min_similarity_to_sentence"] = round(min(sims), 4)
    return out


def _language(use_llm: bool) -> dict:
    from annotate.augment import VERBS, generate_variants
    from annotate.embed import SemanticUnavailable, load_embedder
    from annotate.textsim import LexicalMatcher, SemanticMatcher
    from schemas.labels import render_sentence

    try:
        emb = load_embedder()
    except SemanticUnavailable as exc:
        emb = None
        print(f"note: {exc}")
    out: dict = {}
    if LIBERO.exists():
        groups = _metrics.load_groups(LIBERO)
        *examined_sets, heldout_set = _metrics.HELDOUT_SETS
        examined = _metrics.load_groups(LIBERO, _metrics.PARAPHRASES, *examined_sets)
        every = _metrics.load_groups(LIBERO, _metrics.PARAPHRASES, *_metrics.HELDOUT_SETS)

        def texts_of(*paths: Path) -> set[str]:
            rows = [x.split("\t") for p in paths for x in p.read_text("utf-8").splitlines()[1:]]
            return {r[1] for r in rows if len(r) == 3 and not r[0].startswith("#")}

        keep = ("precision", "recall", "positive_pairs", "negative_pairs", "merges_across_tasks")
        matchers = {"lexical": LexicalMatcher()}
        if emb is not None:
            matchers["semantic"] = SemanticMatcher(emb)
        for name, m in matchers.items():
            r = _metrics.pair_scores(m, groups)
            e = _metrics.pair_scores(m, examined, focus=texts_of(*examined_sets))
            h = _metrics.pair_scores(m, every, focus=texts_of(heldout_set))
            sh = _metrics.split_halves(m, groups)
            out[f"pairs_{name}"] = {k: r[k] for k in ("texts", "groups", *keep)} | {
                "merges": r["merges"]
            }
            out[f"pairs_{name}_examined"] = {k: e[k] for k in keep} | {"misses": e["misses"]}
            out[f"pairs_{name}_heldout"] = {k: h[k] for k in keep} | {
                "misses": h["misses"], "merges": h["merges"],
            }  # fmt: skip
            out[f"halves_{name}"] = {k: v for k, v in sh.items() if k != "wrong"}
    else:
        out["pairs"] = f"skipped: {LIBERO} absent"
    steps = [
        {"step_id": f"{p}/{o}/{h}", "primitive": p, "object": o, "hand": h,
         "sentence": render_sentence(p, o, h)}
        for p in VERBS for h in ("right", "left", "both") for o in GRID_OBJECTS
    ]  # fmt: skip
    grammar = [
        (st, generate_variants(st["primitive"], st["object"], st["hand"], sentence=st["sentence"]))
        for st in steps
    ]
    out["diversity_grammar"] = _diversity(grammar, emb)
    if use_llm:
        import os

        from annotate.paraphrase import LLMParaphraser

        para = LLMParaphraser(
            os.environ["UMI_LLM_BASE_URL"], os.environ["UMI_LLM_MODEL"],
            os.environ.get("UMI_LLM_API_KEY", ""),
            cache_dir=Path(tempfile.gettempdir()) / "umi-llm-bench-cache",
        )  # fmt: skip
        llm = [(st, para.variants(st)) for st in steps]
        out["diversity_llm"] = _diversity(llm, emb) | {
            "from_model": para.stats.from_model, "from_grammar": para.stats.from_grammar,
        }  # fmt: skip
    else:
        out["diversity_llm"] = "not measured (run with --llm and UMI_LLM_BASE_URL / UMI_LLM_MODEL)"
    return out


def _print_language(lang: dict) -> None:
    for k, v in lang.items():
        if isinstance(v, dict):
            v = {a: b for a, b in v.items() if a not in ("misses", "merges")}
        print(f"{k}: {v}")


def _label_level(data: Path, level: str, stats: dict) -> dict:
    """Simulate, ingest and label every session of ``LEVELS[level]``; score the labels and
    the trivial baselines on the same episodes."""
    from annotate.signals import compute_signals

    total, per_task, rows, t_label = Scorer(tol=5), {}, [], 0.0
    scored = []  # (truth, t_ns, signals) per episode, for the baselines
    for seed, task in LEVELS[level][0]:
        session, episodes = _session(data, seed, task, level)
        out = data / f"labels_{level}_s{seed}_{task}"
        # Fresh labels every run: sidecars left by an earlier run would keep their clips.
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        account = label_folder(episodes, out, seed=0)
        t_label += time.perf_counter() - t0
        truth = load_truth(session)
        sc = per_task.setdefault(task, Scorer(tol=5))
        one = Scorer(tol=5)
        for mcap in sorted(episodes.glob("*.mcap")):
            ep = read_episode(mcap)
            doc = load_labels(out / f"{ep.episode_id}.labels.json")
            for s in (total, sc, one):
                s.add(truth, ep.t_ns, doc)
            scored.append((truth, ep.t_ns, compute_signals(ep)))
            if doc.steps:
                w, d = _variant_stats(doc)
                stats["worst"], stats["dups"] = min(stats["worst"], w), stats["dups"] + d
                stats["labels"] += len(doc.steps)
        r = one.result()
        clips_per_episode = [
            len(_metrics.truth_ranges(truth, read_episode(m).t_ns)[0])
            for m in sorted(episodes.glob("*.mcap"))
        ]
        rows.append(
            {"seed": seed, "task": task, "episodes": account["episodes_in"],
             "truth_clips_per_episode": clips_per_episode, **r}
        )  # fmt: skip
    common = _metrics.most_common_primitive([(t, ts) for t, ts, _ in scored])
    base = {k: Scorer(tol=5) for k in _metrics.BASELINES}
    for truth, t_ns, sig in scored:
        for k, doc in _metrics.baseline_docs(sig, common).items():
            base[k].add(truth, t_ns, doc)
    result = total.result()
    result["baselines"] = {k: base[k].result()[k] for k in _metrics.BASELINES}
    result["baselines_did"] = dict(_metrics.BASELINES, primitive_acc=f"every frame {common!r}")
    result.update(
        resolution=list(LEVELS[level][1]),
        minutes_per_session=MINUTES,
        episodes=len(scored),
        label_seconds=round(t_label, 2),
        sessions=rows,
        per_task={k: v.result() for k, v in per_task.items()},
        confusion=total.confusion_table(),
    )
    return result


def _print_level(level: str, r: dict) -> None:
    print(f"== level {level}: {len(r['sessions'])} sessions, {r['episodes']} episodes")
    print(
        f"{'seed':>4} {'task':>5} {'eps':>4} {'clips':>5} "
        f"{'clip_iou':>9} {'bnd_f1':>7} {'prim':>6} {'hand':>6}"
    )
    for x in r["sessions"]:
        if not x["episodes"]:
            print(
                f"{x['seed']:>4} {x['task']:>5}    0  no episodes (ingest quarantined the session)"
            )
            continue
        print(
            f"{x['seed']:>4} {x['task']:>5} {x['episodes']:>4} "
            f"{sum(x['truth_clips_per_episode']):>5} {x['clip_iou']:9.3f} "
            f"{x['boundary_f1']:7.3f} {x['primitive_acc']:6.3f} {x['hand_acc']:6.3f}"
        )
    print(f"{'figure':>14} {'value':>7} {'baseline':>9} {'margin':>7} {'target':>7}")
    for k, target in TARGETS.items():
        v, b = r[k], r["baselines"][k]
        ok = v >= target and v - b >= MARGIN
        verdict = ("ok" if ok else "MISS") if level == "human" else "(targets are for human)"
        print(f"{k:>14} {v:7.3f} {b:9.3f} {v - b:+7.3f} {'>= ' + str(target):>7} {verdict}")
    print(
        f"{'':>14} boundary precision {r['boundary_precision']:.3f}, "
        f"recall {r['boundary_recall']:.3f}; {r['truth_clips']} truth clips"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True, help="write the results here")
    ap.add_argument("--data", type=Path, help="reuse simulated sessions in this folder")
    ap.add_argument("--with-faults", action="store_true", help="also label faulty sessions")
    ap.add_argument("--language-only", action="store_true", help="only the language figures")
    ap.add_argument(
        "--no-language", action="store_true", help="skip the language figures (development runs)"
    )
    ap.add_argument("--levels", default=",".join(LEVELS), help="realism levels, comma-separated")
    ap.add_argument("--sessions", type=int, help="only the first N sessions of each level")
    ap.add_argument("--llm", action="store_true", help="also measure the LLM backend's variants")
    args = ap.parse_args()
    lang = {} if args.no_language else _language(args.llm)
    _print_language(lang)
    if args.language_only:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"language": lang}, indent=2) + "\n")
        return 0
    data = args.data or Path(tempfile.mkdtemp(prefix="umi-annotate-bench-"))
    data.mkdir(parents=True, exist_ok=True)
    stats = {"worst": 10**9, "dups": 0, "labels": 0}
    if args.sessions:
        for lv, (sessions, res) in LEVELS.items():
            LEVELS[lv] = (sessions[: args.sessions], res)
    levels = {lv: _label_level(data, lv, stats) for lv in args.levels.split(",") if lv}
    result: dict = {
        "levels": levels,
        "targets": {"at_level": "human", **TARGETS, "margin_over_baseline": MARGIN},
        "min_variants_per_label": stats["worst"] if stats["labels"] else 0,
        "duplicate_variants": stats["dups"],
        "labels": stats["labels"],
        "language": lang,
    }
    if args.with_faults:
        faulty = []
        for seed, task, faults in FAULTY:
            _, episodes = _session(data, seed, task, next(iter(levels)), faults)
            out = data / f"labels_s{seed}_{task}_faults"
            shutil.rmtree(out, ignore_errors=True)
            acc = label_folder(episodes, out, seed=0)
            faulty.append(
                {
                    "seed": seed,
                    "task": task,
                    "faults": list(faults),
                    **{
                        k: acc[k]
                        for k in ("episodes_in", "episodes_labelled", "clips", "steps", "variants")
                    },
                    "failed": acc["failed"],
                    "skipped": acc["skipped"],
                }
            )
        result["faulty_sessions"] = faulty
    for lv, r in levels.items():
        _print_level(lv, r)
    print(
        f"min_variants_per_label {result['min_variants_per_label']} (target >= 19), "
        f"duplicate_variants {stats['dups']} (target 0), {stats['labels']} labels"
    )
    for f in result.get("faulty_sessions", []):
        print(
            f"faults {f['faults']}: {f['episodes_in']} in, {f['episodes_labelled']} labelled, "
            f"{f['steps']} steps, failed {len(f['failed'])}"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``umi annotate``: task clips, steps, human review, augmentation and instruction de-duplication.

Exit codes: 0 done; 1 the run completed but some episodes failed; 2 bad usage or input.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from annotate.backends import RuleLabeler, VLMLabeler
from annotate.chat import config_from_env as chat_config
from annotate.dedup import dedup as run_dedup
from annotate.dedup import read_instructions
from annotate.embed import SemanticUnavailable
from annotate.paraphrase import LLMParaphraser
from annotate.pipeline import Account, run_augment, run_steps, run_tasks
from annotate.remote import with_storage
from annotate.review import export_review, import_review
from annotate.sidecar import episode_paths, labels_target
from annotate.textsim import FRAME_THRESHOLD, NEAR_THRESHOLD, SEMANTIC_THRESHOLD, get_matcher
from annotate.vlm import config_from_env
from schemas.atomic import writable_dir, writable_file, write_text_atomic
from schemas.cli import EXIT_FAILED, EXIT_USAGE, console, fail, user_errors
from schemas.episode_read import EpisodeReadError, read_episode
from schemas.problems import ValidationError
from schemas.storage import is_remote, parse_storage_options
from schemas.versioning import SchemaVersionError

app = typer.Typer(
    help="Label episodes: task clips (tasks), fine-grained steps (steps), human review "
    "(export / import), language augmentation (augment) and test-set de-duplication (dedup). "
    "Labels are JSON sidecars (schemas/labels_v1.md); MCAPs are never rewritten.",
    no_args_is_help=True,
)
EPISODES = typer.Argument(
    ..., help="EPISODE.mcap files or folders of *.mcap (paths or URLs: s3://...)."
)
LABELS_DIR = typer.Option(
    None,
    "--labels-dir",
    metavar="DIR|URL",
    help="Write DIR/{episode_id}.labels.json instead of the sidecar beside each episode.",
)
STORAGE_OPTIONS = typer.Option(
    None,
    "--storage-options",
    metavar="JSON",
    help="fsspec options for URL episodes and labels folders (default: the AWS_* variables).",
)
FORCE = typer.Option(False, "--force", help="Relabel records a person edited (else kept).")


class _Bar:
    def __enter__(self):
        self.p = Progress(
            TextColumn("{task.description:>10}"),
            BarColumn(),
            MofNCompleteColumn(),
            console=console,
            transient=True,
        )
        self.p.__enter__()
        self.tasks: dict[str, int] = {}
        return self

    def __call__(self, name: str, done: int, total: int) -> None:
        if name not in self.tasks:
            self.tasks[name] = self.p.add_task(name, total=total)
        self.p.update(self.tasks[name], completed=done, total=total)

    def __exit__(self, *exc):
        return self.p.__exit__(*exc)


def _finish(acc: Account, what: str) -> None:
    for note in acc.notes:
        console.print(f"[yellow]note[/]: {note}")
    for ep, reason in acc.skipped:
        console.print(f"[yellow]skipped[/] {ep}: {reason}")
    for ep, reason in acc.failed:
        console.print(f"[red]failed[/] {ep}: {reason}")
    console.print(
        f"{what}: {acc.episodes_in} in, {len(acc.labelled)} labelled "
        f"({acc.written} written, {acc.unchanged} unchanged), {len(acc.skipped)} skipped, "
        f"{len(acc.failed)} failed; {acc.clips} clips, {acc.steps} steps, {acc.variants} variants"
    )
    if acc.episodes_in == 0:
        fail("no episodes given or found")
    if acc.failed:
        raise typer.Exit(EXIT_FAILED)


def _check_exist(paths: Sequence[str | Path], labels_dir: str | Path | None = None) -> None:
    missing = [str(p) for p in paths if not is_remote(p) and not Path(p).exists()]
    if missing:
        fail(f"not found: {', '.join(missing)}")
    if labels_dir is not None:  # once, before any episode, not as every episode's failure
        writable_dir(labels_dir, "labels folder")


@app.command()
@user_errors
def tasks(
    episodes: list[str] = EPISODES,
    labels_dir: str | None = LABELS_DIR,
    force: bool = FORCE,
    storage_options: str | None = STORAGE_OPTIONS,
):
    """Stage 1: task-level clips (frame range, task id, instruction) from operator events,
    still periods and tracking gaps."""
    _check_exist(episodes, labels_dir)
    so = parse_storage_options(storage_options)
    with _Bar() as bar:
        acc = with_storage(
            episodes, labels_dir, so, lambda eps, ld: run_tasks(eps, ld, force, progress=bar)
        )
    _finish(acc, "tasks")


@app.command()
@user_errors
def steps(
    episodes: list[str] = EPISODES,
    labels_dir: str | None = LABELS_DIR,
    force: bool = FORCE,
    backend: str = typer.Option("rule", help="rule (offline, default) or vlm."),
    vlm_base_url: str | None = typer.Option(
        None,
        help="OpenAI-compatible base URL, e.g. http://127.0.0.1:8000/v1 (env UMI_VLM_BASE_URL).",
    ),
    vlm_model: str | None = typer.Option(None, help="Model name (env UMI_VLM_MODEL)."),
    vlm_api_key: str | None = typer.Option(
        None, help="API key (env UMI_VLM_API_KEY or OPENAI_API_KEY).", show_default=False
    ),
    storage_options: str | None = STORAGE_OPTIONS,
):
    """Stage 2: fine-grained steps (primitive, hand, object, sentence) inside each clip, on the
    existing sidecar (stage 1 runs first where there is none)."""
    _check_exist(episodes, labels_dir)
    if backend == "rule":
        labeler: RuleLabeler | VLMLabeler = RuleLabeler()
    elif backend == "vlm":
        cfg = config_from_env(vlm_base_url, vlm_model, vlm_api_key)
        if not cfg["base_url"] or not cfg["model"]:
            fail(
                "--backend vlm needs --vlm-base-url and --vlm-model "
                "(or UMI_VLM_BASE_URL / UMI_VLM_MODEL)"
            )
        labeler = VLMLabeler(**cfg)
    else:
        fail(f"unknown backend {backend!r} (rule or vlm)")
    so = parse_storage_options(storage_options)
    with _Bar() as bar:
        acc = with_storage(
            episodes,
            labels_dir,
            so,
            lambda eps, ld: run_steps(eps, ld, force, labeler, progress=bar),
        )
    _finish(acc, "steps")


@app.command()
@user_errors
def augment(
    paths: list[Path] = typer.Argument(..., help="Sidecars (*.labels.json), episodes, or folders."),
    labels_dir: Path | None = LABELS_DIR,
    seed: int = typer.Option(0, help="Same seed, same variants."),
    force: bool = typer.Option(False, "--force", help="Regenerate variants a person edited."),
    backend: str = typer.Option("grammar", help="grammar (offline, default) or llm."),
    llm_base_url: str | None = typer.Option(
        None, help="OpenAI-compatible base URL (env UMI_LLM_BASE_URL)."
    ),
    llm_model: str | None = typer.Option(None, help="Model name (env UMI_LLM_MODEL)."),
    llm_api_key: str | None = typer.Option(
        None, help="API key (env UMI_LLM_API_KEY or OPENAI_API_KEY).", show_default=False
    ),
    llm_cache: Path | None = typer.Option(
        None, help="Reply cache folder (default: .llm-cache/ beside the first sidecar)."
    ),
    llm_timeout: float = typer.Option(60.0, help="Seconds per request."),
):
    """Per step label, ~16 rewrites and ~3 simplified variants (no exact or near duplicates),
    from a grammar over its primitive, object and hand, or (--backend llm) from an LLM, every
    reply checked and short ones filled from the grammar; stored in steps[].variants."""
    _check_exist(paths, labels_dir)
    paraphraser = None
    if backend == "llm":
        cfg = _llm_config(llm_base_url, llm_model, llm_api_key)
        cache = llm_cache or (labels_dir or _first_dir(paths)) / ".llm-cache"
        paraphraser = LLMParaphraser(
            base_url=cfg["base_url"],
            model=cfg["model"],
            api_key=cfg["api_key"],
            cache_dir=cache,
            timeout_s=llm_timeout,
        )
    elif backend != "grammar":
        fail(f"unknown backend {backend!r} (grammar or llm)")
    with _Bar() as bar:
        acc = run_augment(paths, labels_dir, seed, force, progress=bar, paraphraser=paraphraser)
    _finish(acc, "augment")


def _llm_config(base_url: str | None, model: str | None, api_key: str | None) -> dict[str, str]:
    cfg = chat_config(base_url, model, api_key, "UMI_LLM")
    if not cfg["base_url"] or not cfg["model"]:
        fail(
            "--backend llm needs --llm-base-url and --llm-model "
            "(or UMI_LLM_BASE_URL / UMI_LLM_MODEL)"
        )
    return cfg


def _first_dir(paths: list[Path]) -> Path:
    p = paths[0]
    return p if p.is_dir() else p.parent


@app.command("export")
@user_errors
def export_cmd(
    episodes: list[Path] = EPISODES,
    labels_dir: Path | None = LABELS_DIR,
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Folder for review files (default: review/ beside the sidecars)."
    ),
    thumbnails: bool = typer.Option(True, help="Write keyframe JPEG thumbnails."),
):
    """Write a review file per episode (labels with frame numbers, one record per line) and
    keyframe thumbnails, for a person to check and correct; then `import` it."""
    _check_exist(episodes)
    if out is not None:
        writable_dir(out, "review folder")
    failed = 0
    eps = episode_paths(episodes)
    for ep in eps:
        try:
            target = labels_target(ep, labels_dir, read_episode(ep).episode_id)
            if not target.exists():
                raise FileNotFoundError(f"{target}: no labels (run tasks and steps first)")
            review = export_review(ep, target, out or target.parent / "review", thumbnails)
            console.print(f"wrote {review}")
        except (OSError, ValidationError, EpisodeReadError, SchemaVersionError) as exc:
            failed += 1
            console.print(f"[red]failed[/] {ep}: {exc}")
    console.print(f"export: {len(eps)} in, {len(eps) - failed} written, {failed} failed")
    if not eps:
        raise typer.Exit(EXIT_USAGE)
    if failed:
        raise typer.Exit(EXIT_FAILED if failed < len(eps) else EXIT_USAGE)


@app.command("import")
@user_errors
def import_cmd(
    reviews: list[Path] = typer.Argument(..., help="Review files written by export."),
    reviewer: str | None = typer.Option(None, help="Pseudonymous reviewer id to record."),
):
    """Validate edited review files strictly and apply them to their sidecars, recording the
    fields a person changed (provenance.edited_fields)."""
    _check_exist(reviews)
    bad = 0
    for r in reviews:
        try:
            path, _, n = import_review(r, reviewer)
            console.print(f"{r}: applied to {path} ({n} record(s) changed)")
        except ValidationError as exc:
            bad += 1
            console.print(f"[red]invalid[/] {exc}")
        except (OSError, SchemaVersionError) as exc:
            bad += 1
            console.print(f"[red]failed[/] {r}: {exc}")
    if bad:
        raise typer.Exit(EXIT_USAGE)


@app.command("dedup")
@user_errors
def dedup_cmd(
    train: list[Path] = typer.Option([], "--train", help="Training instruction files (repeat)."),
    test: list[Path] = typer.Option(..., "--test", help="Evaluation instruction files (repeat)."),
    out: Path | None = typer.Option(None, "-o", "--out", help="Write the report (JSON) here."),
    threshold: float | None = typer.Option(
        None,
        help=f"Near-duplicate similarity, 0..1 (default {NEAR_THRESHOLD} lexical, "
        f"{SEMANTIC_THRESHOLD} semantic; {FRAME_THRESHOLD} where the verb and object tables "
        "alone make the sentences agree).",
    ),
    method: str = typer.Option(
        "auto",
        help="lexical, semantic (needs umi-pipeline[semantic]) or auto (semantic when installed).",
    ),
    explain: bool = typer.Option(False, "--explain", help="Also print near misses."),
):
    """Report the evaluation instructions that duplicate training ones (exact after
    normalisation, or near: lexical, similarity >= threshold with words only added or dropped; or
    semantic, the same actions and objects and embedding similarity >= threshold), and repeats
    within the test set: each one that should be removed, and why. The files are not changed;
    -o writes the report (JSON). Files: labels sidecars, {key: text} JSON, TSV with a 'language'
    column, or text with one instruction per line."""
    _check_exist([*train, *test])
    if out:
        writable_file(out, "dedup report")
    try:
        matcher, notice = get_matcher(method, threshold)
    except (ValueError, SemanticUnavailable) as exc:
        fail(str(exc))
    if notice:
        console.print(f"[yellow]note[/]: {notice}")
    threshold = matcher.threshold
    if not 0.0 < threshold <= 1.0:
        fail("--threshold must be in (0, 1]")
    tr = [i for f in train for i in read_instructions(f)]
    te = [i for f in test for i in read_instructions(f)]
    result = run_dedup(tr, te, threshold, matcher=matcher, explain=explain)
    result.notice = notice
    report = result.report()
    report["train_in"] = len(tr)
    for r in result.removed:
        score = "" if r.reason.startswith("exact") else f" (score {r.score:.3f})"
        console.print(
            f"would remove {r.item.where} {r.item.text!r}: {r.reason}{score} of "
            f"{r.match.where} {r.match.text!r}"
        )
    for m in result.near_misses:
        console.print(
            f"near miss {m.item.where} {m.item.text!r}: {m.score:.3f} to {m.match.text!r} "
            f"({m.why_not})"
        )
    console.print(
        f"dedup ({result.method}): {len(te)} test in, {len(result.kept)} kept, {len(result.removed)} "
        f"reported to remove {report['removed_by_reason']} (no file changed); {len(tr)} train"
    )
    if out:
        write_text_atomic(out, json.dumps(report, indent=2, ensure_ascii=False) + "\n")

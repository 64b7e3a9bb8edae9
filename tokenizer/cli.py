"""``umi tokenizer``: train, evaluate, encode shards with, and export the RVQ action tokenizer."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from schemas.action_bounds import MAX_OUT_OF_RANGE_FRACTION
from schemas.atomic import writable_dir, write_text_atomic
from schemas.cli import EXIT_FAILED, console, fail, out, user_errors
from schemas.storage import is_remote
from tokenizer.config import ConfigMismatchError, TrainConfig

app = typer.Typer(
    name="tokenizer",
    help=(
        "RDT2's RVQ action tokenizer: (24, 20) action chunks <-> 27 int16 tokens. Train on shards "
        "or episodes, evaluate, fill action_token.npy into shards, export."
    ),
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
)


def _bar() -> Progress:
    return Progress(
        TextColumn("{task.description:>10}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        console=console,
    )


def _eval_table(val: dict, title: str) -> Table:
    table = Table(title=title)
    for col in ("depth", "tokens", "pos mm (mean/p95)", "rot rad (mean/p95)", "grip mm (mean/p95)"):
        table.add_column(col, justify="right")
    for p in val["prefixes"]:
        table.add_row(
            str(p["depth"]),
            str(p["tokens"]),
            f"{p['pos_mm_mean']:.2f} / {p['pos_mm_p95']:.2f}",
            f"{p['rot_rad_mean']:.4f} / {p['rot_rad_p95']:.4f}",
            f"{p['grip_mm_mean']:.2f} / {p['grip_mm_p95']:.2f}",
        )
    return table


def _levels_line(val: dict) -> str:
    return ", ".join(
        f"{lv['group'][:3]}{lv['depth']} {lv['utilization']:.2f}/{lv['perplexity']:.0f}"
        for lv in val["levels"]
    )


@app.command()
@user_errors
def train(
    source: Annotated[
        str,
        typer.Argument(
            help="A shard folder (shard-*.tar + stats.json; or its URL, s3://..., streamed) or "
            "episode .mcap files."
        ),
    ],
    out_dir: Annotated[
        Path, typer.Option("-o", "--out", help="Checkpoint folder (created or resumed).")
    ],
    steps: Annotated[int, typer.Option(min=1, help="Total optimiser steps.")] = TrainConfig.steps,
    batch_size: Annotated[
        int, typer.Option(min=1, help="Chunks per step (per rank).")
    ] = TrainConfig.batch_size,
    lr: Annotated[float, typer.Option(help="Peak AdamW learning rate.")] = TrainConfig.lr,
    warmup_steps: Annotated[int, typer.Option(min=0)] = TrainConfig.warmup_steps,
    val_fraction: Annotated[
        float, typer.Option(help="Episodes held out (episode sources; shards use their split).")
    ] = 0.1,
    checkpoint_every: Annotated[int, typer.Option(min=0, help="Steps between checkpoints.")] = 500,
    device: Annotated[
        str, typer.Option(help="auto (CUDA when present), cpu, cuda, cuda:N.")
    ] = "auto",
    threads: Annotated[int, typer.Option(min=0, help="CPU threads (0: torch's default).")] = 0,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[
        bool,
        typer.Option("--resume/--restart", help="Resume a checkpoint in --out, or start over."),
    ] = True,
    model_config: Annotated[
        Path | None,
        typer.Option(
            help="A JSON file of ModelConfig fields to change from RDT2's layout, e.g. "
            '{"train_encoder": true} or {"quantizer": {"codebook_size": 512}}.',
        ),
    ] = None,
) -> None:
    """Train (or resume) the tokenizer; [bold]torchrun --nproc-per-node N[/] runs it with DDP."""
    from tokenizer.config import model_config_from_dict
    from tokenizer.train import train as run_train

    mcfg = None
    if model_config is not None:
        try:
            mcfg = model_config_from_dict(json.loads(Path(model_config).read_text()))
        except (OSError, json.JSONDecodeError, TypeError, ConfigMismatchError) as exc:
            fail(f"{model_config}: not a model config ({exc})")

    tcfg = TrainConfig(
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        val_fraction=val_fraction,
        checkpoint_every=checkpoint_every,
        device=device,
        threads=threads,
        seed=seed,
    )
    # Before the progress bar, which would sit above the error.
    if not is_remote(source) and not Path(source).exists():
        fail(f"{source}: no such file or folder")
    writable_dir(out_dir, "checkpoint folder")  # before training, not after it
    with _bar() as bar:
        task = bar.add_task("train", total=steps, info="")

        def progress(step: int, total: int, m: dict) -> None:
            info = (
                f"loss {m['loss']:.4f} util {m['min_utilization']:.2f} "
                f"ppl {min(m['perplexity']):.0f}-{max(m['perplexity']):.0f} "
                f"restarted {m['dead_restarted']} | {m['chunks_per_s']:.0f} chunks/s"
            )
            bar.update(task, completed=step, total=total, info=info)

        result = run_train(source, out_dir, mcfg, train_cfg=tcfg, progress=progress, resume=resume)
    if result.resumed_from:
        console.print(f"resumed from step {result.resumed_from}")
    acc = ", ".join(f"{k} {v}" for k, v in result.account.items())
    console.print(f"data: {acc}", highlight=False)
    console.print(
        f"held out ({result.split_from}): {len(result.held_out_episodes)} episode(s), "
        f"listed in {out_dir / 'config.json'} (held_out_episodes)",
        highlight=False,
    )
    for warning in result.warnings:
        console.print(f"[bold yellow]warning:[/] {warning}", highlight=False)
    if result.val:
        out.print(_eval_table(result.val, f"round trip on {result.val['split']} chunks"))
        out.print(f"levels (utilisation/perplexity): {_levels_line(result.val)}")
    out.print(f"checkpoint: {out_dir}")


@app.command("eval")
@user_errors
def eval_(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint folder.")],
    source: Annotated[Path, typer.Argument(help="Shard folder or episodes to evaluate on.")],
    split: Annotated[str, typer.Option(help="val, train or all chunks of the source.")] = "val",
    out_file: Annotated[
        Path | None, typer.Option("-o", "--out", help="Write the figures (JSON) here.")
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the figures as JSON on stdout, not tables.")
    ] = False,
) -> None:
    """Round-trip error per depth prefix and codebook usage on a source's chunks."""
    from tokenizer.api import Tokenizer
    from tokenizer.evaluate import eval_source, evaluate_rvq

    if split not in ("val", "train", "all"):
        fail(f"--split must be val, train or all, got {split!r}")
    tok = Tokenizer.load(checkpoint)
    data, note = eval_source(checkpoint, source)  # episodes: the checkpoint's held-out ones
    if note:
        console.print(note, highlight=False)
    chunks = {"val": data.val, "train": data.train, "all": data.chunks}[split]
    if split == "val" and len(chunks) == 0:
        console.print("no held-out episodes in the source: evaluating on all chunks")
        chunks = data.chunks
    res = evaluate_rvq(tok, chunks)
    if out_file:
        write_text_atomic(out_file, json.dumps(res, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    out.print(_eval_table(res, f"{len(chunks)} chunks ({split})"))
    out.print(f"levels (utilisation/perplexity): {_levels_line(res)}")
    out.print(
        f"decode failures: {res['decode_failures']}, on random tokens: {res['random_decode_failures']}"
    )


@app.command()
@user_errors
def encode(
    shards_dir: Annotated[Path, typer.Argument(help="Shard folder with manifest.json.")],
    tokenizer: Annotated[
        Path | None,
        typer.Option("--tokenizer", metavar="CKPT", help="Tokenizer checkpoint folder."),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option("--checkpoint", "-c", hidden=True, help="Old name of --tokenizer."),
    ] = None,
    name: Annotated[str | None, typer.Option(help="Tokenizer name for the manifest.")] = None,
    allow_out_of_range: Annotated[
        bool,
        typer.Option(
            "--allow-out-of-range",
            help="Encode even when more than --max-out-of-range of the samples lie outside the "
            "tokenizer's training bounds (they are clamped into them and counted either way).",
        ),
    ] = False,
    max_out_of_range: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="Largest fraction of samples outside the training bounds encoded without "
            "--allow-out-of-range.",
        ),
    ] = MAX_OUT_OF_RANGE_FRACTION,
) -> None:
    """Fill {key}.action_token.npy into every shard (atomically, shard by shard; idempotent).

    A shard that cannot be read whole, does not match its manifest sha256 or carries a pickle
    member is left untouched and listed; the others go on; exits 1 when any was left. Samples
    outside the tokenizer's training bounds (5 % margin) are clamped into them, flagged in
    manifest.json and warned about; above --max-out-of-range nothing is written (exit 2) unless
    --allow-out-of-range.
    """
    from tokenizer.encode_shards import UNLIKE_TRAINING_FACTOR, encode_shards, out_of_range_warning

    tokenizer = tokenizer or checkpoint
    if tokenizer is None:
        fail("Missing option '--tokenizer CKPT'")

    with _bar() as bar:
        task = bar.add_task("tokenize", total=None, info="")

        def progress(_: str, done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        rep = encode_shards(
            shards_dir,
            tokenizer,
            progress=progress,
            name=name,
            allow_out_of_range=allow_out_of_range,
            max_out_of_range=max_out_of_range,
        )
    out.print(
        f"{rep.shards} shard(s): {len(rep.written)} written, {len(rep.skipped)} already tokenized "
        f"by this checkpoint, {len(rep.failed)} failed; {rep.samples} samples; checkpoint "
        f"{rep.checkpoint_sha256}"
    )
    for f in rep.failed:
        console.print(
            f"[red]failed[/] {f.shard}: {escape(f.error)}", highlight=False, soft_wrap=True
        )
    if rep.worst_pos_mm_p95 is not None:
        held = "" if rep.heldout_pos_mm_p95 is None else f" (held-out {rep.heldout_pos_mm_p95:.2f})"
        out.print(
            f"round trip: position p95 {rep.worst_pos_mm_p95:.2f} mm in the worst shard{held}"
        )
    warning = out_of_range_warning(rep)
    if warning:
        console.print(f"[bold yellow]warning:[/] {warning}", highlight=False)
    if rep.unlike_training:
        console.print(
            f"[bold yellow]warning:[/] {len(rep.unlike_training)} shard(s) reconstruct far worse "
            f"than the checkpoint's held-out data (p95 over {UNLIKE_TRAINING_FACTOR:g}x), e.g. "
            f"{rep.unlike_training[0]}: their motion is unlike what the tokenizer was trained on; "
            "train it on such data (umi tokenizer train), see umi tokenizer eval",
            highlight=False,
        )
    if not rep.ok:
        raise typer.Exit(EXIT_FAILED)


@app.command()
@user_errors
def export(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint folder.")],
    out_dir: Annotated[
        Path | None,
        typer.Option("-o", "--out", help="Folder to write (weights, config, README)."),
    ] = None,
    out_old: Annotated[
        Path | None, typer.Argument(hidden=True, help="Old place of --out.", show_default=False)
    ] = None,
) -> None:
    """A standalone inference folder: model.safetensors, config.json, README.md (token layout)."""
    from tokenizer.export import export_checkpoint

    out_dir = out_dir or out_old
    if out_dir is None:
        fail("Missing option '-o' / '--out'")
    export_checkpoint(checkpoint, out_dir)
    out.print(f"exported to {out_dir}")

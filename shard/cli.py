"""``umi shard`` and ``umi bounds``: plain functions with typer annotations, and a local ``app``.

``umi/cli.py`` mounts them with ``app.command(name="shard")(shard_command)`` and
``app.command(name="bounds")(bounds_command)``. ``--tokenizer CKPT`` calls the module-level
:data:`TOKENIZE` hook, ``TOKENIZE(ckpt, shards_dir)``, after the shards are written (the CLI sets it
to the tokenizer stage's shard encoder; this stage never imports the tokenizer).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table

from schemas.action_bounds import DEFAULT_TOL, StatsError, bounds_cover, load_stats
from shard.inputs import InputError
from shard.run import ShardAccount, ShardOptions, run_shard

__all__ = [
    "TOKENIZE",
    "FACE_BLURRER",
    "shard_command",
    "bounds_command",
    "app",
    "parse_split",
    "parse_bytes",
]

# Set by the umi CLI: (tokenizer checkpoint, shards dir) -> None, adds action_token.npy members.
TOKENIZE: Callable[[Path, Path], None] | None = None
# Set by the umi CLI: () -> an image transform (side, rgb) -> rgb that blurs faces (curate stage).
FACE_BLURRER: Callable[[], Callable] | None = None

console = Console(stderr=True)
out = Console()


def _fail(message: str, code: int = 2) -> NoReturn:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def parse_split(text: str) -> float:
    """``"val=0.05"`` or ``"0.05"`` -> 0.05 (the validation fraction of episodes)."""
    m = re.fullmatch(r"\s*(?:val\s*=\s*)?([0-9]*\.?[0-9]+)\s*", text)
    if not m or not 0 <= float(m.group(1)) < 1:
        raise InputError(f"--split: expected val=FRACTION with 0 <= FRACTION < 1, got {text!r}")
    return float(m.group(1))


_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "kib": 2**10, "mib": 2**20,
          "gib": 2**30}  # fmt: skip


def parse_bytes(text: str) -> int:
    """``"1GB"``, ``"500MiB"``, ``"123456"`` -> bytes."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", text)
    if not m or m.group(2).lower() not in _UNITS:
        raise InputError(f"--shard-bytes: expected a size such as 1GB or 500MiB, got {text!r}")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def print_summary(account: ShardAccount, console_out: Console = out) -> None:
    """The run's account as a table: samples, shards, frames dropped by reason, episodes."""
    table = Table(title=f"Shards in {account.out_dir}", show_lines=False)
    table.add_column("")
    table.add_column("count", justify="right")
    m = account.manifest
    for split, v in m["splits"].items():
        table.add_row(
            f"{split}: samples in {v['shards']} shard(s), {len(v['episodes'])} episode(s)",
            str(v["samples"]),
        )
    table.add_row("frames in", str(account.frames_in))
    for reason, n in sorted(account.dropped.items()):
        table.add_row(f"  dropped: {reason}", str(n))
    if account.filtered:
        table.add_row("episodes filtered out (--where)", str(len(account.filtered)))
    if account.failed:
        table.add_row("[red]episodes failed[/]", str(len(account.failed)))
    console_out.print(table)
    for f in account.failed:
        console_out.print(
            f"[red]failed[/] {f['episode']}: {escape(f['error'])}", highlight=False, soft_wrap=True
        )
    for f in account.filtered:
        console_out.print(
            f"filtered {f['episode']}: {escape(f['reason'])}", highlight=False, soft_wrap=True
        )
    if account.up_to_date:
        console_out.print(
            "Up to date: same inputs and options as the shards there; nothing written."
        )


def _face_blurrer():
    if FACE_BLURRER is None:
        _fail("--blur-faces: the face blurrer is not available in this installation")
    return FACE_BLURRER()


def shard_command(
    episodes: Annotated[
        list[Path],
        typer.Argument(help="Episode .mcap files, folders of them, or episodes.parquet catalogs."),
    ],
    out_dir: Annotated[
        Path, typer.Option("-o", "--out", help="Shards folder (train shards; val/ for validation).")
    ],
    labels: Annotated[
        Path | None,
        typer.Option(help="Folder of DIR/{episode_id}.labels.json (default: beside each episode)."),
    ] = None,
    jobs: Annotated[int, typer.Option(min=1, help="Episodes encoded in parallel.")] = 1,
    split: Annotated[
        str, typer.Option(help="Validation share of episodes (split by episode): val=FRACTION.")
    ] = "val=0.05",
    where: Annotated[
        str | None,
        typer.Option(
            help="Catalog filter, e.g. 'pose_valid_fraction>=0.95,task_family=surface_interaction'"
            " (ops >= <= > < = !=; a|b alternatives)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the split and the episode shuffle.")] = 0,
    shard_samples: Annotated[int, typer.Option(min=1, help="Most samples per shard.")] = 20_000,
    shard_bytes: Annotated[str, typer.Option(help="Most bytes per shard (1GB, 500MiB).")] = "1GB",
    jpeg_quality: Annotated[int, typer.Option(min=1, max=100, help="JPEG quality.")] = 90,
    tokenizer: Annotated[
        Path | None,
        typer.Option(help="RVQ tokenizer checkpoint: add action_token.npy to every sample."),
    ] = None,
    blur_faces: Annotated[
        bool,
        typer.Option(help="Blur faces in the camera images (offline detector) before resizing."),
    ] = False,
) -> None:
    """Write RDT2-layout WebDataset shards (image.jpg, action.npy, meta.json per frame) with
    instructions.json, stats.json and manifest.json.

    One sample per labelled frame whose 24 future steps are valid for both arms; every other frame
    is counted by reason. Same inputs and seed give byte-identical shards; an interrupted run
    resumes where it stopped. Exits 1 when episodes failed or nothing was written, 2 on bad input.
    """
    try:
        options = ShardOptions(
            val_fraction=parse_split(split),
            seed=seed,
            shard_samples=shard_samples,
            shard_bytes=parse_bytes(shard_bytes),
            jpeg_quality=jpeg_quality,
            where=where,
            labels_dir=labels,
            jobs=jobs,
            image_transform=_face_blurrer() if blur_faces else None,
        )
    except InputError as exc:
        _fail(str(exc))
    after = None
    if tokenizer is not None:
        if TOKENIZE is None:
            _fail("--tokenizer: the tokenizer stage is not available in this installation")
        if not tokenizer.exists():
            _fail(f"--tokenizer: {tokenizer}: no such checkpoint")

        tokenize = TOKENIZE  # checked above; a closure would see the module global unchecked

        def after(shards_dir: Path) -> None:
            tokenize(tokenizer, shards_dir)

    try:
        with Progress(
            TextColumn("{task.description:>14}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
        ) as bar:
            tasks: dict[str, TaskID] = {}

            def progress(name: str, done: int, total: int) -> None:
                if name not in tasks:
                    tasks[name] = bar.add_task(name, total=total or None)
                bar.update(tasks[name], completed=done, total=total or None)

            account = run_shard(episodes, out_dir, options, progress=progress, after_write=after)
    except InputError as exc:
        _fail(str(exc))
    print_summary(account)
    raise typer.Exit(0 if account.ok else 1)


def bounds_command(
    tokenizer_or_stats: Annotated[
        Path,
        typer.Argument(help="Tokenizer checkpoint folder (config.json 'stats'), or a stats.json."),
    ],
    shards_dir: Annotated[Path, typer.Argument(help="Shards folder (its stats.json), or a file.")],
    tol: Annotated[float, typer.Option(help="Slack in metres.")] = DEFAULT_TOL,
) -> None:
    """Check that a tokenizer's training limits cover a shard set's position and gripper range.

    Exits 0 when covered, 1 listing every dimension that is not, 2 when a file cannot be read.
    """
    try:
        trained, trained_file = load_stats(tokenizer_or_stats)
        data, data_file = load_stats(shards_dir)
    except StatsError as exc:
        _fail(str(exc))
    problems = bounds_cover(trained, data, tol=tol, file=str(data_file))
    if not problems:
        out.print(
            f"covered: {data_file} lies within the bounds of {trained_file}",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
        raise typer.Exit(0)
    out.print(f"[red]not covered[/]: {len(problems)} bound(s) of {trained_file} exceeded")
    for p in problems:
        out.print(f"  - {p}", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(1)


app = typer.Typer(name="shard", no_args_is_help=True, pretty_exceptions_enable=False)
app.command(name="shard")(shard_command)
app.command(name="bounds")(bounds_command)

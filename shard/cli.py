"""``umi shard`` and ``umi bounds``: plain functions with typer annotations, and a local ``app``.

``make_shard_command(tokenize=..., face_blurrer=...)`` builds the ``umi shard`` command; ``umi/``
passes the two stages it joins (this stage never imports the tokenizer or curate):

- ``tokenize(ckpt, shards_dir, allow_out_of_range)`` runs after the shards are written
  (``--tokenizer CKPT``) and adds ``action_token.npy`` to every sample (refusing, with a user
  error, when too many samples lie outside the tokenizer's bounds and that is not allowed);
- ``face_blurrer()`` returns the image transform ``(side, rgb) -> rgb`` of ``--blur-faces``.

Without them, those options are refused with a clear error (this package's own ``app``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from schemas.action_bounds import (
    DEFAULT_TOL,
    MAX_OUT_OF_RANGE_FRACTION,
    RANGE_MARGIN_FRACTION,
    bounds_cover,
    dim_name,
    load_stats,
)
from schemas.actions import NORMALIZED_DIMS
from schemas.atomic import writable_dir
from schemas.cli import (
    EXIT_FAILED,
    EXIT_OK,
    ExecutorOption,
    LabelsUrlOption,
    RayAddressOption,
    StorageOptionsOption,
    console,
    fail,
    out,
    progress_bar,
    user_errors,
)
from schemas.shard_manifest import MANIFEST_FILE, read_manifest
from schemas.storage import parse_storage_options
from schemas.verify import shard_mismatches
from shard.bounds import ChunkCoverage, chunk_coverage
from shard.inputs import InputError
from shard.run import ShardAccount, ShardOptions, run_shard

__all__ = [
    "Tokenize",
    "FaceBlurrer",
    "make_shard_command",
    "shard_command",
    "bounds_command",
    "app",
    "parse_split",
    "parse_bytes",
]

# (tokenizer checkpoint, shards dir, allow out-of-range) -> None: adds action_token.npy members.
Tokenize = Callable[[Path, Path, bool], None]
# () -> an image transform (side, rgb uint8 (H, W, 3)) -> rgb that blurs faces.
FaceBlurrer = Callable[[], Callable]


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
    for split, v in account.manifest.splits.items():
        table.add_row(
            f"{split}: samples in {v.shards} shard(s), {len(v.episodes)} episode(s)",
            str(v.samples),
        )
    # Episode frames: one per time step, all cameras together (ingest counts camera frames).
    table.add_row("episode frames in (time steps)", str(account.frames_in))
    for reason, n in sorted(account.dropped.items()):
        table.add_row(f"  dropped: {reason}", str(n))
    if account.filtered:
        table.add_row("episodes filtered out (--where)", str(len(account.filtered)))
    if account.qc_excluded:
        table.add_row("[yellow]episodes left out: QC error flags[/]", str(len(account.qc_excluded)))
    if account.failed:
        table.add_row("[red]episodes failed[/]", str(len(account.failed)))
    console_out.print(table)
    for f in account.failed:
        console_out.print(
            f"[red]failed[/] {f.episode}: {escape(f.error)}", highlight=False, soft_wrap=True
        )
    for g in account.filtered:
        console_out.print(
            f"filtered {g.episode}: {escape(g.reason)}", highlight=False, soft_wrap=True
        )
    for g in account.qc_excluded:
        console_out.print(
            f"[yellow]left out[/] {g.episode}: {escape(g.reason)}", highlight=False, soft_wrap=True
        )
    for r in account.redone:
        console_out.print(
            f"[yellow]written again[/] {escape(r.file)}: {escape(r.reason)}",
            highlight=False,
            soft_wrap=True,
        )
    if account.up_to_date:
        console_out.print(
            "Up to date: same inputs and options as the shards there; nothing written."
        )


def make_shard_command(
    tokenize: Tokenize | None = None, face_blurrer: FaceBlurrer | None = None
) -> Callable[..., None]:
    """The ``umi shard`` command; ``tokenize`` enables ``--tokenizer``, ``face_blurrer``
    ``--blur-faces`` (see the module docstring)."""

    @user_errors
    def shard_command(
        episodes: Annotated[
            list[str],
            typer.Argument(
                help="Episode .mcap files, folders of them, or episodes.parquet catalogs "
                "(paths or URLs: s3://...)."
            ),
        ],
        out_dir: Annotated[
            str,
            typer.Option(
                "-o",
                "--out",
                help="Shards folder or URL (train shards; val/ for validation).",
            ),
        ],
        labels_dir: LabelsUrlOption = None,
        labels_old: Annotated[
            Path | None, typer.Option("--labels", hidden=True, help="Old name of --labels-dir.")
        ] = None,
        jobs: Annotated[int, typer.Option(min=1, help="Episodes encoded in parallel.")] = 1,
        executor: ExecutorOption = "local",
        ray_address: RayAddressOption = None,
        split: Annotated[
            str,
            typer.Option(help="Validation share of episodes (split by episode): val=FRACTION."),
        ] = "val=0.05",
        where: Annotated[
            str | None,
            typer.Option(
                help="Catalog filter, e.g. 'pose_valid_fraction>=0.95 and no_flag(swapped_grippers)'"
                " (the language of `umi catalog filter --where`, README)."
            ),
        ] = None,
        seed: Annotated[int, typer.Option(help="Seed of the split and the episode shuffle.")] = 0,
        shard_samples: Annotated[int, typer.Option(min=1, help="Most samples per shard.")] = 20_000,
        shard_bytes: Annotated[
            str, typer.Option(help="Most bytes per shard (1GB, 500MiB).")
        ] = "1GB",
        jpeg_quality: Annotated[int, typer.Option(min=1, max=100, help="JPEG quality.")] = 90,
        tokenizer: Annotated[
            Path | None,
            typer.Option(
                "--tokenizer",
                metavar="CKPT",
                help="RVQ tokenizer checkpoint: add action_token.npy to every sample.",
            ),
        ] = None,
        include_flagged: Annotated[
            bool,
            typer.Option(
                "--include-flagged",
                help="Also shard episodes that `umi qc detect` flagged with error severity (left "
                "out by default, counted in manifest.json qc_excluded).",
            ),
        ] = False,
        allow_out_of_range: Annotated[
            bool,
            typer.Option(
                "--allow-out-of-range",
                help="With --tokenizer: encode even when over 1 % of the samples lie outside the "
                "tokenizer's training bounds (they are clamped and counted either way).",
            ),
        ] = False,
        blur_faces: Annotated[
            bool,
            typer.Option(
                help="Blur faces in the camera images (offline detector) before resizing."
            ),
        ] = False,
        storage_options: StorageOptionsOption = None,
    ) -> None:
        if labels_old is not None:
            console.print("[yellow]note[/]: --labels is now --labels-dir", highlight=False)
            labels_dir = labels_dir or str(labels_old)
        transform = None
        if blur_faces:
            if face_blurrer is None:
                fail(
                    "--blur-faces: this command was built without the face blurrer; run `umi shard`"
                )
            transform = face_blurrer()
        options = ShardOptions(
            val_fraction=parse_split(split),
            seed=seed,
            shard_samples=shard_samples,
            shard_bytes=parse_bytes(shard_bytes),
            jpeg_quality=jpeg_quality,
            where=where,
            labels_dir=labels_dir,
            jobs=jobs,
            image_transform=transform,
            executor=executor,
            ray_address=ray_address,
            include_flagged=include_flagged,
            storage_options=parse_storage_options(storage_options),
        )
        after = None
        if tokenizer is not None:
            if tokenize is None:
                fail("--tokenizer: this command was built without the tokenizer; run `umi shard`")
            if not tokenizer.exists():
                fail(f"--tokenizer: {tokenizer}: no such checkpoint")

            def after(shards_dir: Path) -> None:
                tokenize(tokenizer, shards_dir, allow_out_of_range)

        writable_dir(out_dir, "shards folder")  # before the work, not at its first write
        with progress_bar(console) as progress:
            account = run_shard(episodes, out_dir, options, progress=progress, after_write=after)
        print_summary(account)
        raise typer.Exit(EXIT_OK if account.ok else EXIT_FAILED)

    shard_command.__doc__ = SHARD_HELP  # typer shows the docstring as the command's help
    return shard_command


SHARD_HELP = """Write RDT2-layout WebDataset shards (image.jpg, action.npy, meta.json per frame) with
instructions.json, stats.json and manifest.json.

One sample per labelled frame whose 24 future steps are valid for both arms; every other frame
is counted by reason. Episodes that `umi qc detect` flagged with error severity are left out
(manifest.json qc_excluded; --include-flagged keeps them). Same inputs and seed give byte-identical
shards, whatever --jobs and --executor (ray: groups of episodes as Ray tasks, a worker that dies
retried); an interrupted run resumes where it stopped; a re-run whose shards no longer match their
manifest sha256 writes them again. Exits 1 when episodes failed or nothing was written, 2 on bad
input.
"""

# Without the stages it joins: what this package's own app and tests mount.
shard_command = make_shard_command()


def _coverage_table(trained, cov: ChunkCoverage) -> Table:
    lo, hi = trained.action.min, trained.action.max
    table = Table(
        title=f"{cov.chunks} chunk(s) in {cov.shards} shard(s) against the trained bounds "
        f"(margin {100 * cov.check.margin_fraction:g} % of each range)"
    )
    for col in ("dim", "trained min", "trained max", "chunks inside"):
        table.add_column(col, justify="right" if col != "dim" else "left")
    fraction = cov.check.coverage()
    for d in NORMALIZED_DIMS:
        name = dim_name(d)
        f = fraction[name]
        colour = "green" if f == 1.0 else ("yellow" if f >= 0.99 else "red")
        table.add_row(name, f"{lo[d]:.4g}", f"{hi[d]:.4g}", f"[{colour}]{100 * f:.2f} %[/]")
    table.add_row("all dims", "", "", f"{100 * (1 - cov.check.fraction_out):.2f} %", style="bold")
    return table


@user_errors
def bounds_command(
    tokenizer_or_stats: Annotated[
        Path,
        typer.Argument(help="Tokenizer checkpoint folder (config.json 'stats'), or a stats.json."),
    ],
    shards_dir: Annotated[Path, typer.Argument(help="Shards folder (its stats.json), or a file.")],
    tol: Annotated[float, typer.Option(help="Slack in metres.")] = DEFAULT_TOL,
    margin: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="Per-chunk check: margin as a fraction of each dim's trained range (the "
            "tokenizer's own, which clamps chunks beyond it).",
        ),
    ] = RANGE_MARGIN_FRACTION,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the result as JSON on stdout, not tables.")
    ] = False,
) -> None:
    """Check that a tokenizer's training limits cover a shard set's position and gripper range.

    Compares the stats' extremes (pass / fail), and for a shard folder also reads every action
    chunk and reports, per dimension, the fraction of chunks inside the trained bounds (with
    --margin), as the tokenizer's encoder checks them. Exits 0 when covered, 1 listing every
    dimension that is not (or when over 1 % of the chunks are outside: what `umi tokenizer
    encode` refuses), 2 when a file cannot be read or a shard no longer matches the folder's
    manifest.json (damaged since its stats were written).
    """
    trained, trained_file = load_stats(tokenizer_or_stats)
    data, data_file = load_stats(shards_dir)
    _check_shards_match(shards_dir)
    problems = bounds_cover(trained, data, tol=tol, file=str(data_file))
    cov = chunk_coverage(trained, shards_dir, margin) if shards_dir.is_dir() else None
    too_many = cov is not None and cov.check.fraction_out > MAX_OUT_OF_RANGE_FRACTION
    covered = not problems and not too_many
    if as_json:
        doc = {
            "covered": covered,
            "problems": [str(p) for p in problems],
            "chunks": None if cov is None else cov.chunks,
            "margin_fraction": margin,
            "chunk_fraction_inside": None if cov is None else 1 - cov.check.fraction_out,
            "chunk_fraction_inside_by_dim": None if cov is None else cov.check.coverage(),
        }
        typer.echo(json.dumps(doc, indent=2))
        raise typer.Exit(EXIT_OK if covered else EXIT_FAILED)
    if cov is not None:
        out.print(_coverage_table(trained, cov))
    if too_many and cov is not None:
        out.print(
            f"[red]not covered[/]: {100 * cov.check.fraction_out:.2f} % of the chunks lie "
            f"outside the trained bounds (over {100 * MAX_OUT_OF_RANGE_FRACTION:g} %)",
            highlight=False,
        )
        if not problems:
            raise typer.Exit(EXIT_FAILED)
    if not problems:
        out.print(
            f"covered: {data_file} lies within the bounds of {trained_file}",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
        raise typer.Exit(EXIT_OK)
    out.print(f"[red]not covered[/]: {len(problems)} bound(s) of {trained_file} exceeded")
    for p in problems:
        out.print(f"  - {p}", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(EXIT_FAILED)


def _check_shards_match(shards_dir: Path) -> None:
    """stats.json speaks for the shards only while they are the ones it was computed with."""
    manifest_path = shards_dir / MANIFEST_FILE
    if not shards_dir.is_dir() or not manifest_path.is_file():
        return
    damaged = shard_mismatches(shards_dir, read_manifest(manifest_path))
    if damaged:
        listed = "; ".join(f"{f.file}: {f.reason}" for f in damaged[:3])
        more = f" (and {len(damaged) - 3} more)" if len(damaged) > 3 else ""
        raise InputError(
            f"{shards_dir}: {len(damaged)} shard(s) do not match {MANIFEST_FILE}, so its stats "
            f"no longer describe them: {listed}{more}; see umi verify, write them again with "
            "umi shard"
        )


app = typer.Typer(name="shard", no_args_is_help=True, pretty_exceptions_enable=False)
app.command(name="shard")(shard_command)
app.command(name="bounds")(bounds_command)

"""``umi verify PATH...``: check shard folders and episode folders before training on them.

The checks are ``schemas.verify``'s (they span artifacts of several stages); this module is only
the command line. Exit 0 when every path passes, 1 when some failed (each failure listed with its
reason), 2 when a path is neither kind of folder.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from schemas.cli import EXIT_FAILED, EXIT_OK, console, progress_bar, user_errors
from schemas.verify import VerifyReport, verify_path


def _unit(report: VerifyReport) -> str:
    if report.kind == "shards":
        return f"{report.checked} shard(s), {report.samples} samples"
    return f"{report.checked} episode(s), {report.samples} frames"


@user_errors
def verify_command(
    paths: Annotated[
        list[Path],
        typer.Argument(help="Shard folders (manifest.json) and episode folders (*.mcap)."),
    ],
    quick: Annotated[
        bool,
        typer.Option(
            "--quick", help="Shards: sizes, sha256 and tar structure only; decode no member."
        ),
    ] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="The reports as JSON on stdout (a list, one per path).")
    ] = False,
) -> None:
    """Verify shard folders (sha256 against manifest.json, every member decodable, sample counts
    as recorded) and episode folders (every MCAP readable whole, frame counts as episodes.parquet
    records).

    Exits 0 when all pass, 1 when some failed (each listed with the reason), 2 on bad usage.
    """
    reports = []
    with progress_bar(console) as progress:
        for p in paths:
            reports.append(verify_path(p, decode=not quick, progress=progress))
    for r in reports:
        if r.ok:
            console.print(f"[green]ok[/] {escape(str(r.path))} ({r.kind}): {_unit(r)}")
            continue
        console.print(
            f"[red]FAILED[/] {escape(str(r.path))} ({r.kind}): {len(r.failures)} problem(s) in "
            f"{_unit(r)}",
            highlight=False,
        )
        for f in r.failures:
            console.print(
                f"  - {escape(f.file)}: {escape(f.reason)}", highlight=False, soft_wrap=True
            )
    if as_json:
        typer.echo(json.dumps([r.to_json() for r in reports], indent=2))
    raise typer.Exit(EXIT_OK if all(r.ok for r in reports) else EXIT_FAILED)

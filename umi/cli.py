"""The ``umi`` command: one subcommand per pipeline stage.

raw session --ingest--> episode .mcap --annotate--> labels --shard--> WebDataset shards --tokenizer-->
RVQ action tokens; ``simulate`` makes a raw session to try it all on, ``demo`` runs every stage that
exists on one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from schemas.cli import console, out, user_errors
from umi.lazy import LazyGroup

app = typer.Typer(
    cls=LazyGroup,
    name="umi",
    help=(
        "Open data pipeline for UMI-style robot learning: raw recording sessions -> MCAP episodes "
        "-> labels -> RDT2 WebDataset shards -> RVQ action tokens."
    ),
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
)


@app.callback()
def _umi() -> None:
    """Open data pipeline for UMI-style robot learning (a group, so that ``demo`` is a subcommand)."""


@app.command()
@user_errors
def demo(
    out_dir: Annotated[
        Path, typer.Option("-o", "--out", help="Folder for everything the demo writes.")
    ] = Path("demo_out"),
    seed: Annotated[int, typer.Option(help="Seed of the simulated session.")] = 0,
    minutes: Annotated[float, typer.Option(min=0.1, help="Length of the simulated session.")] = 2.0,
    tokenizer_steps: Annotated[
        int, typer.Option(min=1, help="Training steps of the demo's small tokenizer.")
    ] = 300,
) -> None:
    """Run every stage that exists on a simulated bimanual session and say what was written where."""
    from umi.demo import run_demo

    run_demo(
        out_dir,
        seed=seed,
        minutes=minutes,
        console=console,
        out=out,
        tokenizer_steps=tokenizer_steps,
    )


def main() -> None:
    app()


if __name__ == "__main__":
    main()

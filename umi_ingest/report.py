"""What ``umi ingest`` prints: a line per finished session and a summary table of the account."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from rich.console import Console
from rich.table import Table


def print_outcome(console: Console, o) -> None:
    if o.status == "quarantined":
        console.print(f"[red]quarantined[/] {o.source}: {o.reason}", highlight=False)
    elif o.status == "skipped":
        console.print(f"[dim]skipped[/] {o.source}: {o.reason}", highlight=False)
    else:
        console.print(
            f"[green]ingested[/] {o.source}: {len(o.episodes)} episode(s), "
            f"{100 * o.raw_used_fraction:.1f} % of frames used",
            highlight=False,
        )
    for note in o.notes[:5]:
        console.print(f"    note: {note}", highlight=False, markup=False)
    if len(o.notes) > 5:
        console.print(
            f"    ... and {len(o.notes) - 5} more notes (all of them in sessions.parquet's notes)",
            highlight=False,
        )


def print_summary(out_console: Console, outcomes: list, out_dir: str | Path) -> None:
    table = Table(title=f"umi ingest -> {out_dir}")
    # Camera frames (every camera's own), where ``umi shard`` counts episode frames (time steps).
    cols = ("session", "status", "episodes", "camera frames in", "written", "dropped", "% used")
    for col in cols:
        table.add_column(col, justify="left" if col in ("session", "status") else "right")
    drops: Counter[str] = Counter()
    for o in outcomes:
        drops.update(o.drops)
        table.add_row(
            o.session_id,
            o.status,
            str(len(o.episodes)),
            str(o.frames_in),
            str(o.frames_written),
            str(sum(o.drops.values())),
            f"{100 * o.raw_used_fraction:.1f}",
        )
    out_console.print(table)
    if drops:
        reasons = Table(title="frames dropped, by reason")
        reasons.add_column("reason")
        reasons.add_column("camera frames", justify="right")
        for reason, n in drops.most_common():
            reasons.add_row(reason, str(n))
        out_console.print(reasons)
    total_in = sum(o.frames_in for o in outcomes)
    total_out = sum(o.frames_written for o in outcomes)
    if total_in:
        out_console.print(
            f"{total_out} of {total_in} camera frames written ({100 * total_out / total_in:.1f} % of "
            f"raw data used); catalog: {str(out_dir).rstrip('/')}/episodes.parquet"
        )

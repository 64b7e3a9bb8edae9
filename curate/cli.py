"""``umi catalog`` (list, filter, summary) and ``umi qc`` (detect, report).

Exit codes: 0 done, 1 a run that completed with failures (episodes that could not be checked),
2 bad usage or input (no catalog there, unknown detector).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from curate.catalog_query import Filter, filter_episodes, load_catalog, summarize
from schemas import catalog
from schemas.atomic import writable_file
from schemas.catalog_filter import FilterError
from schemas.cli import (
    EXIT_FAILED,
    EXIT_OK,
    ExecutorOption,
    RayAddressOption,
    StorageOptionsOption,
    console,
    fail,
    out,
    user_errors,
)

catalog_app = typer.Typer(
    help="Query the Parquet episode catalog that `umi ingest` writes.", no_args_is_help=True
)
qc_app = typer.Typer(
    help="QC detectors over ingested episodes, and an HTML report.", no_args_is_help=True
)
LIST_COLUMNS = (
    "episode_id",
    "task_id",
    "task_family",
    "site",
    "duration_s",
    "pose_valid_fraction",
    "tag_detection_rate",
    "qc_flags",
)
CatalogPath = Annotated[
    Path, typer.Argument(help="Catalog folder (with episodes.parquet) or the file.")
]


def _table(rows: list[dict], columns=LIST_COLUMNS, title: str = "") -> Table:
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(
            *[
                f"{v:.3g}"
                if isinstance(v, float)
                else ", ".join(v)
                if isinstance(v, list)
                else str(v)
                for v in (r.get(c) for c in columns)
            ]
        )
    return t


def print_summary(path: Path, con: Console | None = None) -> dict:
    """Print the catalog summary as rich tables (what `make demo` shows); return it."""
    con = con or out
    s = summarize(load_catalog(path))
    con.print(
        f"[bold]{s['episodes']}[/bold] episodes from {s['sessions']} sessions, "
        f"{s['hours']:.3f} h; {s['raw_used_fraction']:.1%} of raw frames used; "
        f"{s['episodes_flagged']} episodes with QC flags"
    )
    for key, unit in (
        ("hours_by_task_family", "h"),
        ("hours_by_site", "h"),
        ("drop_reasons_frames", "frames"),
        ("quarantined_sessions", "sessions"),
        ("qc_flags_by_detector", "flags"),
    ):
        if s[key]:
            t = Table(title=key.replace("_", " "))
            t.add_column(key.split("_by_")[-1] if "_by_" in key else "reason")
            t.add_column(unit, justify="right")
            for k, v in s[key].items():
                t.add_row(str(k), f"{v:.3f}" if isinstance(v, float) else str(v))
            con.print(t)
    return s


@catalog_app.command("list")
@user_errors
def list_cmd(
    path: CatalogPath,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """List every episode of the catalog."""
    cat = load_catalog(path)
    _emit(cat.episodes, as_json, f"{len(cat.episodes)} episodes")


def _emit(rows, as_json, title):
    if as_json:
        for r in rows:
            typer.echo(json.dumps(r, default=str))
    else:
        out.print(_table(rows, title=title))


@catalog_app.command("filter")
@user_errors
def filter_cmd(
    path: CatalogPath,
    min_duration: Annotated[float | None, typer.Option(help="Shortest episode kept (s).")] = None,
    max_duration: Annotated[float | None, typer.Option(help="Longest episode kept (s).")] = None,
    task_family: Annotated[
        list[str] | None, typer.Option(help="Keep these families (repeatable).")
    ] = None,
    task_id: Annotated[
        list[str] | None, typer.Option(help="Keep these task ids (repeatable).")
    ] = None,
    site: Annotated[list[str] | None, typer.Option(help="Keep these sites (repeatable).")] = None,
    min_pose_valid: Annotated[
        float | None, typer.Option(help="Least pose-valid share, 0..1.")
    ] = None,
    min_gripper_valid: Annotated[
        float | None, typer.Option(help="Least width-valid share.")
    ] = None,
    min_tag_detection: Annotated[
        float | None, typer.Option(help="Least finger-tag rate, 0..1.")
    ] = None,
    max_jitter_mm: Annotated[float | None, typer.Option(help="Most pose jitter (mm RMS).")] = None,
    max_pose_gap_ms: Annotated[float | None, typer.Option(help="Longest pose gap (ms).")] = None,
    # One spelling each: a flag named no-... has no useful negation (--no-no-...).
    no_ingest_flags: Annotated[
        bool, typer.Option("--no-ingest-flags", help="Drop episodes with ingest QC flags.")
    ] = False,
    no_qc_errors: Annotated[
        bool,
        typer.Option(
            "--no-qc-errors", help="Drop episodes with an error flag from `umi qc detect`."
        ),
    ] = False,
    exclude_detector: Annotated[
        list[str] | None, typer.Option(help="Drop episodes this detector flagged.")
    ] = None,
    where: Annotated[
        str | None,
        typer.Option(
            help="Filter expression, e.g. 'duration_s>=2 and no_flag(swapped_grippers)' (README);"
            " and-ed with the options above."
        ),
    ] = None,
    ids: Annotated[bool, typer.Option("--ids", help="Print only the kept episode ids.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
    show_dropped: Annotated[bool, typer.Option(help="Also list dropped episodes and why.")] = False,
) -> None:
    """Keep the episodes that pass every criterion given; report how many were dropped and why."""
    cat = load_catalog(path)
    f = Filter(
        min_duration_s=min_duration,
        max_duration_s=max_duration,
        task_family=task_family,
        task_id=task_id,
        site=site,
        min_pose_valid=min_pose_valid,
        min_gripper_valid=min_gripper_valid,
        min_tag_detection=min_tag_detection,
        max_jitter_mm=max_jitter_mm,
        max_pose_gap_ms=max_pose_gap_ms,
        no_ingest_flags=no_ingest_flags,
        no_qc_errors=no_qc_errors,
        exclude_detectors=exclude_detector,
        where=where,
    )
    try:
        kept, dropped = filter_episodes(cat, f)
    except FilterError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False)
        raise typer.Exit(2) from None
    if ids:
        for r in kept:
            typer.echo(r["episode_id"])
    else:
        _emit(kept, as_json, f"{len(kept)} of {len(cat.episodes)} episodes kept")
    if show_dropped:
        for eid, why in dropped.items():
            console.print(f"dropped {eid}: {'; '.join(why)}", highlight=False)
    console.print(f"{len(cat.episodes)} in = {len(kept)} kept + {len(dropped)} dropped")


@catalog_app.command("summary")
@user_errors
def summary_cmd(
    path: CatalogPath,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Hours per task family and per site, % of raw data used, drop reasons, QC flags."""
    catalog = load_catalog(path)
    if as_json:
        typer.echo(json.dumps(summarize(catalog), indent=2))
    else:
        print_summary(path)


@qc_app.command("detect")
@user_errors
def detect_cmd(
    episodes: Annotated[
        list[str],
        typer.Argument(help="Episode .mcap files or catalog folders (paths or URLs: s3://...)."),
    ],
    detector: Annotated[list[str] | None, typer.Option(help="Run only these (repeatable).")] = None,
    jobs: Annotated[int, typer.Option(min=1, help="Episodes checked in parallel.")] = 1,
    executor: ExecutorOption = "local",
    ray_address: RayAddressOption = None,
    storage_options: StorageOptionsOption = None,
) -> None:
    """Run the QC detectors; upsert qc_flags.parquet and qc_episodes.parquet beside the catalog.

    Each episode is one task (--executor ray: a Ray task; a worker that dies is retried). Remote
    episodes are downloaded into a scratch folder ($UMI_SCRATCH) with their catalogs, and the two
    tables are uploaded back beside them when their bytes changed.
    """
    from rich.progress import Progress

    from curate.detect import detect
    from schemas.executor import ExecutorOptions
    from schemas.storage import local_inputs, parse_storage_options, push_back

    run_on = ExecutorOptions(kind=executor, jobs=jobs, ray_address=ray_address)

    so = parse_storage_options(storage_options)
    local = local_inputs(episodes, so)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("qc detect", total=None)
        report = detect(
            local,
            detector,
            lambda _n, done, total: bar.update(task, completed=done, total=total),
            executor=run_on,
        )
    push_back(episodes, local, so, [catalog.QC_FLAGS_FILE, catalog.QC_EPISODES_FILE])
    n_flags = sum(len(f) for f in report.flags.values())
    for eid, flags in report.flags.items():
        for f in flags:
            out.print(
                f"{eid} [{f.severity}] {f.detector} frames {f.frame_start}..{f.frame_end - 1}: "
                f"{f.reason}",
                highlight=False,
            )
    for path, why in report.failed.items():
        console.print(f"[red]failed[/red] {path}: {why}", highlight=False)
    console.print(
        f"{len(report.checked) + len(report.failed)} episodes in = {len(report.checked)} "
        f"checked ({n_flags} flags) + {len(report.failed)} unreadable"
    )
    raise typer.Exit(EXIT_FAILED if report.failed else EXIT_OK)


def write_qc_html(path: Path, out: Path) -> Path:
    """Write the QC report of a catalog folder or one episode to ``out`` (what `make demo` calls)."""
    from curate.report import write_report

    return write_report(path, out)


@qc_app.command("report")
@user_errors
def report_cmd(
    path: Annotated[Path, typer.Argument(help="Catalog folder, episodes.parquet or one .mcap.")],
    out_file: Annotated[Path, typer.Option("-o", "--out", help="HTML file to write.")] = Path(
        "report.html"
    ),
) -> None:
    """Self-contained HTML: timelines, distributions and thumbnails of flagged frames."""
    if not path.exists():
        fail(f"{path}: no such file or folder")
    writable_file(out_file, "HTML report")  # before the report is built
    write_qc_html(path, out_file)
    console.print(f"wrote {out_file}")

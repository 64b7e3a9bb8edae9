"""The ``umi`` command: one subcommand per pipeline stage.

raw session --ingest--> episode .mcap --annotate--> labels --shard--> WebDataset shards --tokenizer-->
RVQ action tokens; ``simulate`` makes a raw session to try it all on, ``demo`` runs every stage that
exists on one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from umi.lazy import LazyGroup
from umi.progress import progress_bar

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
console = Console(stderr=True)
out = Console()


def _fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 480x360, got {text!r}") from None
    if w < 160 or h < 120 or w % 2 or h % 2:
        raise typer.BadParameter("width and height must be even and at least 160x120")
    return w, h


@app.command()
def simulate(
    out_dir: Annotated[
        Path, typer.Argument(help="Folder to write the session into (new or empty).")
    ],
    seed: Annotated[
        int, typer.Option(help="Random seed; the same seed gives byte-identical files.")
    ] = 0,
    minutes: Annotated[float, typer.Option(min=0.1, help="Length of the recording.")] = 2.0,
    resolution: Annotated[
        str, typer.Option(help="Camera resolution WIDTHxHEIGHT; the real rig is 1440x1080.")
    ] = "480x360",
    fault: Annotated[
        list[str] | None,
        typer.Option(help="Inject a named fault (repeatable); see --list-faults."),
    ] = None,
    offset_ms: Annotated[
        float | None, typer.Option(help="Camera-to-tracker clock offset; random 20-60 ms if unset.")
    ] = None,
    task: Annotated[
        str | None, typer.Option(help="Task brief id (default: chosen by seed).")
    ] = None,
    list_faults: Annotated[
        bool, typer.Option("--list-faults", help="List faults and exit.")
    ] = False,
    calibration: Annotated[
        bool,
        typer.Option(
            "--calibration",
            help="Write a calibration recording (still poses at a ChArUco board, TCP pivots) "
            "for `umi calibrate` instead; same --seed = same rig as the session.",
        ),
    ] = False,
) -> None:
    """Write a simulated bimanual recording session in raw session format v1.

    Two wrist cameras (H.264 MP4 + per-frame timestamps), three VIVE tracker pose logs (two grippers
    and a static reference) on a host clock offset from the cameras', operator START/STOP events,
    and a ground_truth/ folder (true poses, widths, clock offset, clips and steps, injected faults)
    that no pipeline stage reads.
    """
    from umi_sim.faults import FAULTS
    from umi_sim.session import SimConfig
    from umi_sim.session import simulate as run
    from umi_sim.task import BRIEFS

    if list_faults:
        for name, (where, what) in FAULTS.items():
            out.print(f"{name:26s} [dim]{where:8s}[/] {what}")
        raise typer.Exit(0)
    if task is not None and task not in BRIEFS:
        _fail(f"unknown task {task!r}; known: {', '.join(sorted(BRIEFS))}")
    if calibration:
        from umi_sim.calibration import simulate_calibration

        try:
            with progress_bar(console) as progress:
                path = simulate_calibration(
                    out_dir, seed=seed, resolution=_parse_resolution(resolution), progress=progress
                )
        except FileExistsError as exc:
            _fail(str(exc))
        out.print(f"Calibration recording in {path}: run `umi calibrate {path}`.")
        raise typer.Exit(0)
    faults = tuple(fault or ())
    unknown = sorted(set(faults) - set(FAULTS))
    if unknown:
        _fail(f"unknown fault(s) {', '.join(unknown)}; see `umi simulate --list-faults`")
    config = SimConfig(
        seed=seed,
        minutes=minutes,
        resolution=_parse_resolution(resolution),
        faults=faults,
        offset_ms=offset_ms,
        task_id=task,
    )
    try:
        with progress_bar(console) as progress:
            result = run(out_dir, config, progress=progress)
    except FileExistsError as exc:
        _fail(str(exc))
    _print_sim_result(result)


def _print_sim_result(result) -> None:
    from rich.table import Table

    table = Table(title=f"Simulated session {result.session_dir}", show_lines=False)
    table.add_column("stream")
    table.add_column("written", justify="right")
    table.add_column("dropped on the rig", justify="right")
    for side, n in result.n_frames.items():
        table.add_row(f"{side}_camera frames", str(n), str(result.n_dropped[side]))
    for serial, n in result.n_tracker_rows.items():
        table.add_row(f"tracker {serial} rows", str(n), "")
    out.print(table)
    out.print(
        f"{result.duration_s:.0f} s recorded, {result.n_episodes} operator episodes; ground truth "
        f"in {result.session_dir / 'ground_truth'} (never read by the pipeline)."
    )


@app.command()
def validate(
    session: Annotated[list[Path], typer.Argument(help="Raw session folder(s) to check.")],
) -> None:
    """Check raw session folders against format v1 and list every problem (file, line or path, field)."""
    from schemas.session import validate_session_dir

    bad = 0
    for path in session:
        problems = validate_session_dir(path)
        if problems:
            bad += 1
            out.print(f"[red]{path}: {len(problems)} problem(s)[/]")
            for p in problems:
                out.print(f"  - {p}", highlight=False, markup=False)
        else:
            out.print(f"[green]{path}: valid raw session v1[/]")
    raise typer.Exit(1 if bad else 0)


@app.command()
def ingest(
    sessions: Annotated[
        list[Path], typer.Argument(help="Raw session folders, or folders of sessions.")
    ],
    out_dir: Annotated[Path, typer.Option("-o", "--out", help="Output folder for episodes.")],
    jobs: Annotated[int, typer.Option(min=1, help="Sessions processed in parallel.")] = 1,
    image_codec: Annotated[
        str,
        typer.Option(help="video: H.264 passed through as CompressedVideo; jpeg: CompressedImage."),
    ] = "video",
    offset_ms: Annotated[
        float | None,
        typer.Option(help="Camera-to-tracker clock offset; overrides estimate and session.json."),
    ] = None,
    pseudonym_secret: Annotated[
        str | None,
        typer.Option(
            envvar="UMI_PSEUDONYM_SECRET",
            show_default=False,
            help="Key (16+ characters) for the HMAC pseudonyms that replace collector ids in "
            "every output. Without it a raw collector id is written as 'withheld'.",
        ),
    ] = None,
) -> None:
    """Fuse the wrist-camera frames and VIVE tracker poses of sessions into MCAP episodes.

    Writes OUT/<session>_epNNNN.mcap (format v1), OUT/episodes.parquet (one QC row per episode),
    OUT/sessions.parquet (the frame account of each session) and OUT/quarantine/<session>.json for
    sessions that could not be used. Unchanged sessions are skipped on a re-run. Exits 1 when any
    session was quarantined, 2 when the output cannot be written.
    """
    from umi.ingest_report import print_outcome, print_summary
    from umi_ingest.run import OutputError, find_sessions, ingest_many
    from umi_ingest.session_ingest import IngestOptions

    if image_codec not in ("video", "jpeg"):
        _fail(f"--image-codec must be video or jpeg, got {image_codec!r}")
    sources = find_sessions(sessions)
    options = IngestOptions(
        image_codec=image_codec, offset_ms=offset_ms, pseudonym_secret=pseudonym_secret
    )
    try:
        with progress_bar(console) as bar:
            outcomes = ingest_many(
                sources,
                out_dir,
                options,
                jobs=jobs,
                progress=lambda src, name, done, total: bar(
                    f"{Path(src).name} {name}", done, total
                ),
                on_done=lambda o: print_outcome(console, o),
            )
    except OutputError as exc:
        _fail(str(exc))
    print_summary(out_console=out, outcomes=outcomes, out_dir=out_dir)
    raise typer.Exit(1 if any(o.status == "quarantined" for o in outcomes) else 0)


@app.command()
def calibrate(
    recording: Annotated[Path, typer.Argument(help="A calibration recording (raw session v1).")],
    write_to: Annotated[
        list[Path] | None,
        typer.Option(help="Session folder(s) whose session.json gets the extrinsics (repeatable)."),
    ] = None,
    holdout: Annotated[float, typer.Option(min=0.05, max=0.5, help="Share held out.")] = 0.2,
    force: Annotated[bool, typer.Option(help="Write even a rejected calibration.")] = False,
) -> None:
    """Tracker-to-camera (hand-eye) and tracker-to-TCP (pivot) extrinsics from a recording.

    Accepted only when the held-out residuals are <= 2 mm and <= 1 deg; then written, with its
    hash, into each --write-to session's session.json. Exits 1 when rejected.
    """
    from umi_ingest.calibrate import CalibrationRejected, calibrate_session, write_calibration

    result = calibrate_session(recording, holdout=holdout)
    for side, g in result.grippers.items():
        state = "[green]accepted[/]" if g.accepted else f"[red]rejected[/]: {g.reason}"
        out.print(
            f"{side} gripper ({g.tracker_serial}): held-out residual {g.residual_mm:.2f} mm, "
            f"{g.residual_deg:.2f} deg from {g.n_still_windows} still windows: {state}",
            highlight=False,
        )
    for target in write_to or []:
        try:
            path = write_calibration(target, result, force=force)
        except (CalibrationRejected, ValueError) as exc:
            _fail(f"{target}: not written: {exc}", code=1)
        out.print(f"wrote the extrinsics into {path}")
    raise typer.Exit(0 if result.accepted else 1)


@app.command()
def demo(
    out_dir: Annotated[
        Path, typer.Option("--out", help="Folder for everything the demo writes.")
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

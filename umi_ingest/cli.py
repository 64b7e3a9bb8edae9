"""``umi validate``, ``umi ingest`` and ``umi calibrate``: typer-annotated functions that ``umi/`` mounts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from schemas.cli import (
    EXIT_FAILED,
    EXIT_OK,
    ExecutorOption,
    RayAddressOption,
    StorageOptionsOption,
    console,
    fail,
    out,
    progress_bar,
    user_errors,
)
from schemas.errors import UserError
from schemas.storage import parse_storage_options


@user_errors
def validate_command(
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
    raise typer.Exit(EXIT_FAILED if bad else EXIT_OK)


@user_errors
def ingest_command(
    sessions: Annotated[
        list[str],
        typer.Argument(help="Raw session folders, or folders of sessions (paths or URLs)."),
    ],
    out_dir: Annotated[
        str, typer.Option("-o", "--out", help="Output folder (or URL: s3://...) for episodes.")
    ],
    jobs: Annotated[int, typer.Option(min=1, help="Sessions processed in parallel.")] = 1,
    executor: ExecutorOption = "local",
    ray_address: RayAddressOption = None,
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
    storage_options: StorageOptionsOption = None,
) -> None:
    """Fuse the wrist-camera frames and VIVE tracker poses of sessions into MCAP episodes.

    Writes OUT/<session>_epNNNN.mcap (format v1), OUT/episodes.parquet (one QC row per episode),
    OUT/sessions.parquet (the frame account of each session) and OUT/quarantine/<session>.json for
    sessions that could not be used, and OUT/catalog_parts/<session>.json (each session's rows and
    input hash, merged into the catalogs at the end). Unchanged sessions are skipped on a re-run.
    Each session is one task (--executor ray: a Ray task; a worker that dies is retried). Sessions
    and OUT may be URLs (s3://bucket/prefix; docs/scale.md): remote sessions are downloaded to a
    scratch folder ($UMI_SCRATCH) first, episodes uploaded whole. Exits 1 when any session was
    quarantined, 2 when the output cannot be written.
    """
    from schemas.executor import ExecutorOptions
    from umi_ingest.report import print_outcome, print_summary
    from umi_ingest.run import find_sessions, ingest_many
    from umi_ingest.session import IngestOptions

    storage = parse_storage_options(storage_options)
    if image_codec not in ("video", "jpeg"):
        fail(f"--image-codec must be video or jpeg, got {image_codec!r}")
    run_on = ExecutorOptions(kind=executor, jobs=jobs, ray_address=ray_address)
    sources = find_sessions(list(sessions), storage)
    options = IngestOptions(
        image_codec=image_codec, offset_ms=offset_ms, pseudonym_secret=pseudonym_secret
    )
    with progress_bar(console) as bar:  # the output folder cannot be written: exit 2
        outcomes = ingest_many(
            sources,
            out_dir,
            options,
            executor=run_on,
            progress=lambda src, name, done, total: bar(f"{_name(src)} {name}", done, total),
            on_done=lambda o: print_outcome(console, o),
            storage_options=storage,
        )
    print_summary(out_console=out, outcomes=outcomes, out_dir=out_dir)
    raise typer.Exit(EXIT_FAILED if any(o.status == "quarantined" for o in outcomes) else EXIT_OK)


def _name(source: str) -> str:
    return str(source).rstrip("/").rsplit("/", 1)[-1]


@user_errors
def calibrate_command(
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
    hash, into each --write-to session's session.json. Exits 1 when rejected, 2 when the recording
    is not a valid calibration recording.
    """
    from umi_ingest.calibration.calibrate import calibrate_session, write_calibration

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
        except UserError as exc:  # rejected, or not a session that has these grippers
            fail(f"{target}: not written: {exc}", code=EXIT_FAILED)
        out.print(f"wrote the extrinsics into {path}")
    raise typer.Exit(EXIT_OK if result.accepted else EXIT_FAILED)

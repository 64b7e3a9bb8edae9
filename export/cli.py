"""``umi export``: episodes to the dataset formats other trainers load.

- ``umi export lerobot``: a LeRobot dataset, format v3.0 (:mod:`export.lerobot`).
- ``umi export umi-zarr``: UMI's diffusion-policy replay buffer (:mod:`export.umi_zarr`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from export.umi_zarr import umi_zarr_command
from schemas.cli import EXIT_OK, LabelsDirOption, console, out, progress_bar, user_errors

app = typer.Typer(
    help="Export episodes to other trainers' dataset formats (LeRobot v3.0, UMI zarr).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


@app.callback()
def main() -> None:
    """Export episodes to other trainers' dataset formats (LeRobot v3.0, UMI zarr)."""


LEROBOT_HELP = (
    "Write episodes as a LeRobot dataset, format v3.0 (meta/info.json, meta/stats.json, "
    "meta/tasks.parquet, meta/episodes/, data/, videos/).\n\n"
    "observation.state holds, per arm (right, then left), the TCP position in metres (world "
    "frame), its orientation as a quaternion x, y, z, w and the gripper width in metres; action "
    "is the next frame's state (the last frame repeats its own). A frame's task is its labels "
    "step sentence, else its clip instruction.\n\n"
    "H.264 episodes are passed through without re-encoding where the layout allows (the summary "
    "says where not, and why); JPEG episodes and --video-codec av1 are encoded. The dataset is "
    "written under a temporary name and renamed when complete; bad input exits 2 and writes "
    "nothing. Mapping: schemas/export_lerobot_v3.md."
)


@app.command("lerobot", help=LEROBOT_HELP)
@user_errors
def lerobot_command(
    episodes: Annotated[
        list[Path],
        typer.Argument(help="Episode .mcap files, folders of them, or episodes.parquet catalogs."),
    ],
    out_dir: Annotated[
        Path, typer.Option("-o", "--out", help="Dataset folder to create (new or empty).")
    ],
    labels_dir: LabelsDirOption = None,
    fps: Annotated[
        int, typer.Option(min=1, help="Frame rate the episodes were recorded at (info.json fps).")
    ] = 30,
    where: Annotated[
        str | None,
        typer.Option(
            help="Catalog filter, e.g. 'pose_valid_fraction>=0.95 and no_flag(swapped_grippers)'"
            " (the language of `umi catalog filter --where`)."
        ),
    ] = None,
    video_codec: Annotated[
        str,
        typer.Option(
            help="h264: pass H.264 through where possible, else encode with libx264; "
            "av1: encode everything with libsvtav1 (LeRobot's default codec)."
        ),
    ] = "h264",
    unlabelled: Annotated[
        str,
        typer.Option(
            help="An episode without labels: 'refuse' (exit 2) or 'brief' (its session's task "
            "brief is the task of every frame)."
        ),
    ] = "refuse",
    data_files_size_mb: Annotated[
        float, typer.Option("--data-file-size-mb", help="Start a new data Parquet file past this.")
    ] = 100.0,
    video_files_size_mb: Annotated[
        float, typer.Option("--video-file-size-mb", help="Start a new MP4 file past this.")
    ] = 200.0,
    threads: Annotated[
        int, typer.Option(min=0, help="FFmpeg threads per video decoder/encoder (0: automatic).")
    ] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    from export.frames import ExportInputError
    from export.lerobot import LeRobotOptions, export_lerobot

    if unlabelled not in ("refuse", "brief"):
        raise ExportInputError(f"--unlabelled {unlabelled!r}: expected 'refuse' or 'brief'")
    options = LeRobotOptions(
        fps=fps,
        video_codec=video_codec,
        labels_dir=labels_dir,
        require_labels=unlabelled == "refuse",
        where=where,
        data_files_size_in_mb=data_files_size_mb,
        video_files_size_in_mb=video_files_size_mb,
        threads=threads,
    )
    with progress_bar(console) as progress:
        summary = export_lerobot(episodes, out_dir, options, progress=progress)
    if as_json:
        out.print_json(json.dumps(summary.to_json()))
        raise typer.Exit(EXIT_OK)
    table = Table(title=f"LeRobot v3.0 dataset: {summary.out_dir}", show_header=False)
    table.add_row("episodes", str(summary.episodes))
    table.add_row("frames", str(summary.frames))
    table.add_row("tasks", str(summary.tasks))
    if summary.filtered:
        table.add_row("filtered out (--where)", str(len(summary.filtered)))
    if summary.unlabelled:
        table.add_row("unlabelled (task = brief)", str(len(summary.unlabelled)))
    for key, v in summary.video.items():
        why = "; ".join(f"{r}: {n}" for r, n in v["reasons"].items())
        table.add_row(
            key,
            f"{v['passthrough']} passed through, {v['encoded']} encoded"
            + (f" ({why})" if why else ""),
        )
    table.add_row("files", ", ".join(f"{k}: {n}" for k, n in summary.files.items()))
    if summary.time_gaps:
        table.add_row(
            "frames after a time gap", f"{summary.time_gaps} (exposure_time_ns has the truth)"
        )
    out.print(table)


# zarr and imagecodecs are imported only when the command runs (the `export` extra).
app.command("umi-zarr")(umi_zarr_command)

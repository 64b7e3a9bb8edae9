"""``umi simulate``: a typer-annotated function that ``umi/`` mounts."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from schemas.atomic import writable_dir
from schemas.cli import EXIT_OK, console, fail, out, progress_bar, user_errors

if TYPE_CHECKING:
    from umi_sim.calibration import Calibrate


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 480x360, got {text!r}") from None
    if w < 160 or h < 120 or w % 2 or h % 2:
        raise typer.BadParameter("width and height must be even and at least 160x120")
    return w, h


def make_simulate_command(calibrate: Calibrate | None = None) -> Callable[..., None]:
    """The ``umi simulate`` command; ``calibrate`` (umi_sim.calibration.Calibrate, which umi.wiring
    joins to ``umi calibrate``) gives ``--realism human`` sessions calibrated extrinsics."""

    @user_errors
    def simulate_command(
        out_dir: Annotated[
            Path | None,
            typer.Option("-o", "--out", help="Folder to write the session into (new or empty)."),
        ] = None,
        out_old: Annotated[
            Path | None, typer.Argument(hidden=True, help="Old place of --out.", show_default=False)
        ] = None,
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
            float | None,
            typer.Option(help="Camera-to-tracker clock offset; random 20-60 ms if unset."),
        ] = None,
        task: Annotated[
            str | None, typer.Option(help="Task brief id (default: chosen by seed).")
        ] = None,
        realism: Annotated[
            str,
            typer.Option(
                help="How human the recording is: 'clean' (scripted minimum-jerk operator, ideal "
                "sensors; the output of before) or 'human' (co-articulated, hesitant, correcting "
                "operator; 1-4 clips per episode; wandering tracker bias, lens distortion, "
                "calibrated extrinsics). See docs/sim_realism.md.",
            ),
        ] = "clean",
        list_faults: Annotated[
            bool, typer.Option("--list-faults", help="List faults and exit.")
        ] = False,
        calibration: Annotated[
            bool,
            typer.Option(
                "--calibration",
                help="Write a calibration recording (still poses at a ChArUco board, TCP pivots) "
                "for `umi calibrate` instead; same --seed and --realism = same rig as the "
                "session.",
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
        from umi_sim.session import REALISM_LEVELS, SimConfig
        from umi_sim.session import simulate as run
        from umi_sim.task import BRIEFS

        if list_faults:
            for name, (where, what) in FAULTS.items():
                out.print(f"{name:26s} [dim]{where:8s}[/] {what}")
            raise typer.Exit(EXIT_OK)
        out_dir = out_dir or out_old
        if out_dir is None:
            fail("Missing option '-o' / '--out': the folder to write the session into")
        if task is not None and task not in BRIEFS:
            fail(f"unknown task {task!r}; known: {', '.join(sorted(BRIEFS))}")
        resolution_wh = _parse_resolution(resolution)
        faults = tuple(fault or ())
        unknown = sorted(set(faults) - set(FAULTS))
        if unknown:
            fail(f"unknown fault(s) {', '.join(unknown)}; see `umi simulate --list-faults`")
        if realism not in REALISM_LEVELS:
            fail(f"--realism: {realism!r} is not one of {', '.join(REALISM_LEVELS)}")
        writable_dir(out_dir, "session folder")  # after the arguments: a refused run leaves nothing
        if calibration:
            from umi_sim.calibration import simulate_calibration

            try:
                with progress_bar(console) as progress:
                    path = simulate_calibration(
                        out_dir,
                        seed=seed,
                        resolution=resolution_wh,
                        progress=progress,
                        realism=realism,
                    )
            except FileExistsError as exc:
                fail(str(exc))
            out.print(f"Calibration recording in {path}: run `umi calibrate {path}`.")
            raise typer.Exit(EXIT_OK)
        config = SimConfig(
            seed=seed,
            minutes=minutes,
            resolution=resolution_wh,
            faults=faults,
            offset_ms=offset_ms,
            task_id=task,
            realism=realism,
        )
        try:
            with progress_bar(console) as progress:
                result = run(out_dir, config, progress=progress, calibrate=calibrate)
        except FileExistsError as exc:
            fail(str(exc))
        _print_sim_result(result)

    return simulate_command


# Without the calibration stage: a ``human`` session then carries the true extrinsics.
simulate_command = make_simulate_command()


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

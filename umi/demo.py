"""``umi demo``: every stage that exists, on one simulated session, then what was written where."""

from __future__ import annotations

import shutil
from pathlib import Path

from rich.console import Console

from umi.progress import progress_bar


def run_demo(out_dir: Path, *, seed: int, minutes: float, console: Console, out: Console) -> None:
    from umi_sim.session import SimConfig, simulate

    out_dir = Path(out_dir)
    session_dir = out_dir / "session"
    if session_dir.exists():
        # The demo owns its folder: a re-run replaces its own earlier output.
        shutil.rmtree(session_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    console.print(f"[bold]1/1 simulate[/] a {minutes:g}-minute bimanual session (seed {seed})")
    with progress_bar(console) as progress:
        result = simulate(session_dir, SimConfig(seed=seed, minutes=minutes), progress=progress)

    from schemas.session import validate_session_dir

    problems = validate_session_dir(session_dir)
    if problems:
        raise SystemExit("simulated session does not validate:\n" + "\n".join(map(str, problems)))

    out.print("\n[bold]Wrote:[/]")
    out.print(f"  {session_dir}/  raw session v1 (validated)")
    out.print(
        f"    {result.duration_s:.0f} s of task {result.task_id}, "
        f"{result.n_episodes} operator episodes (START..STOP)"
    )
    for side, n in result.n_frames.items():
        out.print(
            f"    {side}_camera.mp4 + {side}_camera_timestamps.csv: {n} frames "
            f"({result.n_dropped[side]} dropped on the rig)"
        )
    for serial, n in result.n_tracker_rows.items():
        out.print(f"    trackers/{serial}.csv: {n} pose rows")
    out.print("    events.csv, session.json")
    out.print("    ground_truth/: true poses, widths, clock offset, clips and steps")
    out.print(
        "\nNot built yet: ingest (DIR/episodes), annotate (DIR/labels), shard (DIR/shards), "
        "tokenizer (DIR/tokenizer), view (DIR/demo.rrd)."
    )

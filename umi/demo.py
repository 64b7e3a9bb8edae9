"""``umi demo``: every stage that exists, on one simulated session, then what was written where."""

from __future__ import annotations

import shutil
from pathlib import Path

from rich.console import Console

from umi.progress import progress_bar

STAGES = 2


def run_demo(out_dir: Path, *, seed: int, minutes: float, console: Console, out: Console) -> None:
    from schemas.session import validate_session_dir
    from umi.ingest_report import print_summary
    from umi_ingest.run import ingest_many
    from umi_ingest.session_ingest import IngestOptions
    from umi_sim.session import SimConfig, simulate

    out_dir = Path(out_dir)
    session_dir, episodes_dir = out_dir / "session", out_dir / "episodes"
    for owned in (session_dir, episodes_dir):
        if owned.exists():
            # The demo owns these folders: a re-run replaces its own earlier output.
            shutil.rmtree(owned)
    out_dir.mkdir(parents=True, exist_ok=True)

    console.print(
        f"[bold]1/{STAGES} simulate[/] a {minutes:g}-minute bimanual session (seed {seed})"
    )
    with progress_bar(console) as progress:
        result = simulate(session_dir, SimConfig(seed=seed, minutes=minutes), progress=progress)
    problems = validate_session_dir(session_dir)
    if problems:
        raise SystemExit("simulated session does not validate:\n" + "\n".join(map(str, problems)))

    console.print(f"[bold]2/{STAGES} ingest[/] the session into MCAP episodes")
    with progress_bar(console) as bar:
        (outcome,) = ingest_many(
            [session_dir],
            episodes_dir,
            IngestOptions(),
            progress=lambda src, name, done, total: bar(name, done, total),
        )
    print_summary(out_console=out, outcomes=[outcome], out_dir=episodes_dir)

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
    out.print(f"  {episodes_dir}/  {len(outcome.episodes)} episode(s), MCAP v1 ({outcome.status})")
    for episode in outcome.episodes:
        out.print(f"    {episode}.mcap")
    if outcome.episodes:
        out.print(f"    open one in Rerun: rerun {episodes_dir / outcome.episodes[0]}.mcap")
    out.print("    episodes.parquet (QC per episode), sessions.parquet (frame account)")
    for camera, clock in outcome.clock.items():
        out.print(
            f"    clock offset {camera}: {clock['offset_ms']:.2f} ms ({clock['source']}, "
            f"confidence {clock['confidence']:.2f})"
        )
    out.print(
        "\nNot built yet: annotate (DIR/labels), shard (DIR/shards), tokenizer (DIR/tokenizer), "
        "view (DIR/demo.rrd)."
    )

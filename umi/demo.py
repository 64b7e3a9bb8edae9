"""``umi demo``: every stage that exists, on one simulated session, then what was written where."""

from __future__ import annotations

import shutil
from pathlib import Path

from rich.console import Console

from schemas.cli import progress_bar

STAGES = 8
# A fixed key so that the demo's pseudonyms are stable; real datasets use their own secret.
DEMO_SECRET = "umi-demo-secret-not-for-real-data"


def run_demo(
    out_dir: Path,
    *,
    seed: int,
    minutes: float,
    console: Console,
    out: Console,
    tokenizer_steps: int = 300,
) -> None:
    import os

    from schemas.session import validate_session_dir
    from umi_ingest.report import print_summary
    from umi_ingest.run import ingest_many
    from umi_ingest.session import IngestOptions
    from umi_sim.session import SimConfig, simulate

    out_dir = Path(out_dir)
    session_dir, episodes_dir = out_dir / "session", out_dir / "episodes"
    labels_dir, shards_dir, tokenizer_dir = (
        out_dir / "labels",
        out_dir / "shards",
        out_dir / "tokenizer",
    )
    rrd, qc_html = out_dir / "demo.rrd", out_dir / "qc.html"
    lerobot_dir = out_dir / "lerobot"
    zarr_path = out_dir / "dataset.zarr.zip"
    for owned in (session_dir, episodes_dir, labels_dir, shards_dir, tokenizer_dir, lerobot_dir):
        if owned.exists():
            # The demo owns these folders: a re-run replaces its own earlier output.
            shutil.rmtree(owned)
    zarr_path.unlink(missing_ok=True)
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
    secret = os.environ.get("UMI_PSEUDONYM_SECRET") or DEMO_SECRET
    with progress_bar(console) as bar:
        (outcome,) = ingest_many(
            [session_dir],
            episodes_dir,
            IngestOptions(pseudonym_secret=secret),
            progress=lambda src, name, done, total: bar(name, done, total),
        )
    print_summary(out_console=out, outcomes=[outcome], out_dir=episodes_dir)
    if not outcome.episodes:
        raise SystemExit("ingest wrote no episode: nothing for the later stages")

    console.print(f"[bold]3/{STAGES} annotate[/] task clips, steps and language variants")
    from annotate.pipeline import label_folder

    with progress_bar(console) as bar:
        labels = label_folder(episodes_dir, labels_dir, seed=seed, progress=bar)
    out.print(
        f"labelled {labels['episodes_labelled']}/{labels['episodes_in']} episodes: "
        f"{labels['clips']} clips, {labels['steps']} steps, {labels['variants']} variants"
        + "".join(f"\n  skipped {s['episode']}: {s['reason']}" for s in labels["skipped"])
        + "".join(f"\n  failed {s['episode']}: {s['reason']}" for s in labels["failed"])
    )

    console.print(
        f"[bold]4/{STAGES} shard[/] into RDT2-layout WebDataset shards (after the QC detectors: "
        "episodes they flag with error severity are left out)"
    )
    from curate.detect import detect
    from shard import shard_episodes
    from shard.cli import print_summary as print_shard_summary

    detect([episodes_dir])
    account = shard_episodes(episodes_dir, labels_dir, shards_dir, seed=seed)
    print_shard_summary(account, out)

    n_samples = sum(account.samples.values())
    if not n_samples:
        raise SystemExit(
            "the shards hold no sample: every episode was left out for QC error flags (listed "
            "above; `umi shard --include-flagged` shards them anyway)"
            if account.qc_excluded and not account.manifest.episodes
            else "the shards hold no sample (no labelled frame with a full action chunk): "
            "simulate a longer session (--minutes)"
        )

    console.print(f"[bold]5/{STAGES} tokenizer[/]: train a small RVQ tokenizer, encode the shards")
    from tokenizer.demo import demo_tokenizer

    with progress_bar(console) as bar:
        tok = demo_tokenizer(
            shards_dir, tokenizer_dir, shards_dir=shards_dir, steps=tokenizer_steps, progress=bar
        )
    out.print(_tokenizer_line(tok))

    console.print(f"[bold]6/{STAGES} qc[/]: catalog summary and HTML report (detectors ran at 4)")
    from curate.cli import print_summary as print_catalog_summary
    from curate.cli import write_qc_html

    print_catalog_summary(episodes_dir, out)
    write_qc_html(episodes_dir, qc_html)

    console.print(
        f"[bold]7/{STAGES} export[/]: the labelled episodes as a LeRobot v3.0 dataset, the first "
        "as UMI's zarr replay buffer"
    )
    from export.lerobot import LeRobotOptions, export_lerobot

    labelled = [
        p
        for p in sorted(episodes_dir.glob("*.mcap"))
        if (labels_dir / f"{p.stem}.labels.json").exists()
    ]
    with progress_bar(console) as bar:
        lerobot = export_lerobot(
            labelled, lerobot_dir, LeRobotOptions(labels_dir=labels_dir), progress=bar
        )
    passed = sum(v["passthrough"] for v in lerobot.video.values())
    encoded = sum(v["encoded"] for v in lerobot.video.values())
    # UMI's JPEG XL setting costs ~50 ms an image here: the demo's replay buffer holds one episode.
    from export.umi_zarr import export_umi_zarr

    with progress_bar(console) as bar:
        replay = export_umi_zarr(
            labelled[:1], zarr_path, labels_dir=labels_dir, jobs=2, progress=bar
        )

    console.print(f"[bold]8/{STAGES} view[/]: the first episode as a Rerun recording")
    from tokenizer import Tokenizer
    from viewer import save_rrd

    first = episodes_dir / f"{outcome.episodes[0]}.mcap"
    save_rrd(
        first,
        rrd,
        labels=labels_dir / f"{outcome.episodes[0]}.labels.json",
        session=session_dir,
    )
    save_rrd(
        shards_dir, out_dir / "demo_shards.rrd", decode_tokens=Tokenizer.load(tokenizer_dir).decode
    )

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
    out.print(f"    {outcome.episodes[0]}.mcap ... {outcome.episodes[-1]}.mcap")
    out.print("    episodes.parquet (QC per episode), sessions.parquet (frame account)")
    out.print("    qc_flags.parquet, qc_episodes.parquet (QC detectors)")
    for camera, clock in outcome.clock.items():
        out.print(
            f"    clock offset {camera}: {clock['offset_ms']:.2f} ms ({clock['source']}, "
            f"confidence {clock['confidence']:.2f})"
        )
    out.print(f"  {labels_dir}/  labels v1 sidecars, one per episode")
    out.print(
        f"  {shards_dir}/  {n_samples} samples in {sum(account.shards.values())} shard(s) "
        "(val/ holds the validation split), instructions.json, instructions_augmented.json, "
        "stats.json, manifest.json"
    )
    out.print(f"  {tokenizer_dir}/  RVQ tokenizer checkpoint (safetensors + config.json)")
    out.print(f"  {qc_html}  QC report")
    out.print(
        f"  {lerobot_dir}/  LeRobot v3.0 dataset: {lerobot.episodes} episodes, {lerobot.frames} "
        f"frames, {lerobot.tasks} tasks; camera videos {passed} passed through, {encoded} encoded"
    )
    out.print(
        f"  {zarr_path}  UMI replay buffer (zarr 2): {len(replay.episode_ends)} demonstration(s), "
        f"{replay.frames} frames, of {labelled[0].stem}"
    )
    out.print(f"  {rrd}  first episode with its labels and raw tracker samples: rerun {rrd}")
    out.print(f"  {out_dir / 'demo_shards.rrd'}  shard samples with decoded tokens")
    out.print(
        f"\nTrain with: shard.loader.make_train_dataset([{str(shards_dir)!r}], batch_size=32)"
    )


def _tokenizer_line(summary: dict) -> str:
    val = summary.get("val") or summary.get("train") or {}
    figures = ", ".join(
        f"{k} {v:.3g}" for k, v in val.items() if isinstance(v, int | float) and "/" not in k
    )
    encode = summary.get("encode", {})
    return (
        f"tokenizer: {summary['steps']} steps; {figures}; "
        f"encoded {encode.get('samples', 0)} samples in {encode.get('shards', 0)} shard(s)"
        + "".join(f"\n  failed {f['shard']}: {f['error']}" for f in encode.get("failed", []))
    )

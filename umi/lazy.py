"""Stage commands loaded on first use, so that ``umi --help`` does not import every stage.

Each stage exports its typer app (a command group) or a typer-annotated function (one command)
from ``<package>/cli.py``; the ``umi`` group lists them by name and summary, and imports a stage
only when its command runs or its own ``--help`` is asked for. An entry ending in ``()`` names a
factory, called on load to build the command: that is how :mod:`umi.wiring` joins two stages.
"""

from __future__ import annotations

import importlib

import typer
from typer.core import TyperCommand, TyperGroup

# name -> ("module:attribute" or "module:factory()", one-line summary), in pipeline order.
STAGES: dict[str, tuple[str, str]] = {
    "simulate": (
        "umi.wiring:simulate_command()",
        "Write a simulated bimanual recording session (raw session format v1, with ground truth).",
    ),
    "validate": (
        "umi_ingest.cli:validate_command",
        "Check raw session folders against format v1, listing every problem.",
    ),
    "ingest": (
        "umi_ingest.cli:ingest_command",
        "Fuse camera frames and VIVE tracker poses into MCAP episodes and a QC catalog.",
    ),
    "calibrate": (
        "umi_ingest.cli:calibrate_command",
        "Tracker-to-camera and tracker-to-TCP extrinsics from a calibration recording.",
    ),
    "annotate": (
        "annotate.cli:app",
        "Task clips, steps, human review, language augmentation and instruction de-duplication.",
    ),
    "shard": (
        "umi.wiring:shard_command()",
        "Write RDT2-layout WebDataset shards, stats and manifest.",
    ),
    "bounds": (
        "shard.cli:bounds_command",
        "Check that a tokenizer's training bounds cover shards.",
    ),
    "verify": (
        "umi.verify:verify_command",
        "Verify shard folders and episode folders: hashes, whole files, counts as recorded.",
    ),
    "tokenizer": (
        "tokenizer.cli:app",
        "Train, evaluate, encode and export the RVQ action tokenizer.",
    ),
    "catalog": ("curate.cli:catalog_app", "List, filter and summarise the episode catalog."),
    "qc": ("curate.cli:qc_app", "Run the QC detectors and write the HTML QC report."),
    "view": ("umi.wiring:view_command()", "Browse sessions, episodes and shards in Rerun."),
    "export": (
        "export.cli:app",
        "Export episodes to LeRobot v3.0 datasets and UMI's zarr replay buffer.",
    ),
}


def load(name: str) -> TyperCommand | TyperGroup:
    spec = STAGES[name][0]
    module, attribute = spec.removesuffix("()").split(":")
    target = getattr(importlib.import_module(module), attribute)
    if spec.endswith("()"):
        target = target()
    if isinstance(target, typer.Typer):
        command = typer.main.get_command(target)
    else:
        single = typer.Typer(pretty_exceptions_enable=False)
        single.command(name=name, help=target.__doc__)(target)
        command = typer.main.get_command(single)
    command.name = name
    # Shell completion is installed for `umi` as a whole, not per stage.
    command.params = [
        p for p in command.params if p.name not in ("install_completion", "show_completion")
    ]
    # typer 0.29 vendors click (typer._click): its Command is not click's, though it acts alike.
    return command  # type: ignore[return-value]


class LazyGroup(TyperGroup):
    """The ``umi`` group: its own commands, then the stages of :data:`STAGES`."""

    _listing = False

    def format_help(self, ctx, formatter):
        self._listing = True  # list stages by their summaries, without importing them
        try:
            return super().format_help(ctx, formatter)
        finally:
            self._listing = False

    def list_commands(self, ctx) -> list[str]:
        own = super().list_commands(ctx)
        head = [c for c in own if c != "demo"]
        return [*head, *(s for s in STAGES if s not in own), *(c for c in own if c == "demo")]

    def get_command(self, ctx, name: str):
        if name not in STAGES:
            return super().get_command(ctx, name)
        if self._listing:
            # typer's own command class: typer 0.29 vendors click, so click itself may be absent.
            return TyperCommand(name, help=STAGES[name][1], short_help=STAGES[name][1])
        return load(name)

"""``umi view PATH``: browse an episode, a raw session or a shard folder in Rerun.

``view_command`` is the typer command (no tokenizer); ``make_view_command(load_decoder)`` builds
the same command with ``--tokenizer CKPT`` wired: ``load_decoder(ckpt)`` returns the
``decode_tokens`` callable (``(N, 27) int16 -> (N, 24, 20)``), so this package never imports the
tokenizer.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import rerun as rr
import typer
from rich.markup import escape

from schemas.atomic import writable_file
from schemas.cli import EXIT_FAILED, console, fail, user_errors
from viewer.api import (
    DecodeTokens,
    ViewSummary,
    default_rrd_path,
    log_source,
    new_recording,
    open_source,
    save_rrd,
)

__all__ = ["view_command", "make_view_command", "app", "has_display", "serve"]

LoadDecoder = Callable[[Path], DecodeTokens]

# One paragraph per line: typer keeps a docstring's line breaks.
HELP = "\n\n".join(
    [
        "Browse an episode, a raw session or a shard folder in Rerun; any other MCAP file (a ROS 2 "
        "bag, a Foxglove recording) is shown with Rerun's own MCAP support, with a summary of "
        "every channel (topic, schema, encoding, messages, whether it was shown).",
        "Without -o/--out or --web: opens the native viewer when a display exists (DISPLAY or "
        "WAYLAND_DISPLAY), else writes PATH's .rrd beside it (or in the current folder) and "
        "says where; open it later with `rerun FILE.rrd`.",
        "Exits 1 when a shard of a shard folder could not be read whole (it is listed and not "
        "shown; the other shards are), 2 when PATH cannot be viewed.",
    ]
)


def has_display() -> bool:
    """Whether a native viewer can open a window here."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_executable() -> str | None:
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


_UNIT = {"shards": "samples", "mcap": "messages shown"}


def _report(summary: ViewSummary, json_out: bool = False) -> None:
    """The account on stderr; with ``json_out`` also as JSON on stdout."""
    d = summary.as_dict()
    where = f" -> {summary.rrd}" if summary.rrd else ""
    console.print(
        f"[bold]{summary.kind}[/] {summary.source}{where}: {d['frames']} "
        f"{_UNIT.get(summary.kind, 'frames')}, {d['entities']} entities, {d['rows']} rows"
    )
    if summary.kind == "mcap":
        console.print(
            f"  foreign MCAP (not an episode): {len(summary.channels)} channels", highlight=False
        )
        for c in summary.channels:
            why = f" ({c['why']})" if c["why"] else ""
            console.print(
                f"  channel {c['id']} {escape(c['topic'])}: {escape(c['schema'] or '-')} "
                f"({escape(c['schema_encoding'] or '-')} / {escape(c['message_encoding'] or '-')}), "
                f"{c['messages']} messages, shown: {c['shown']}{escape(why)}",
                highlight=False,
            )
    if json_out:
        print(json.dumps(d, indent=2), flush=True)
    for what, n in sorted(summary.dropped.items()):
        console.print(f"  [yellow]not shown[/] {n} x {what}")
    for note in summary.notes:
        console.print(f"  [yellow]note[/] {note}")
    for failed in summary.failed:
        console.print(f"  [red]failed[/] {escape(failed)}", highlight=False, soft_wrap=True)


def _exit(summary: ViewSummary) -> None:
    """Exit 1 when an input (a shard) could not be read at all: shown, but not all of it."""
    if summary.failed:
        raise typer.Exit(EXIT_FAILED)


def serve(
    source,
    decode_tokens: DecodeTokens | None,
    web_port: int,
    grpc_port: int,
    block: bool = True,
    json_out: bool = False,
) -> tuple[str, ViewSummary]:
    """Serve the recording over gRPC and the web viewer; returns the browser URL. Blocking, it
    prints the URL on stdout (with ``json_out``: the account as JSON, the URL in ``url``)."""
    rec = new_recording(source)
    grpc_url = rec.serve_grpc(grpc_port=grpc_port, default_blueprint=source.blueprint)
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
    summary = log_source(rec, source, decode_tokens)
    rec.flush()
    url = f"http://localhost:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
    if block:
        _report(summary)
        console.print(f"web viewer: [bold]{url}[/]  (Ctrl-C to stop)")
        if json_out:
            print(json.dumps({**summary.as_dict(), "url": url}, indent=2), flush=True)
        else:
            print(url, flush=True)
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    return url, summary


def make_view_command(load_decoder: LoadDecoder | None = None) -> Callable[..., None]:
    """The ``umi view`` command; ``load_decoder`` enables ``--tokenizer``."""

    @user_errors
    def view_command(
        path: Annotated[
            Path,
            typer.Argument(
                help="An episode .mcap (its labels sidecar is picked up), a raw session folder "
                "(session.json), a shard folder (shard-*.tar), or any other .mcap.",
                show_default=False,
            ),
        ],
        save: Annotated[
            Path | None,
            typer.Option("-o", "--out", help="Write the recording to this .rrd file and exit."),
        ] = None,
        save_old: Annotated[
            Path | None, typer.Option("--save", hidden=True, help="Old name of --out.")
        ] = None,
        web: Annotated[
            bool,
            typer.Option("--web", help="Serve the web viewer and print its URL (Ctrl-C stops)."),
        ] = False,
        labels: Annotated[
            Path | None,
            typer.Option("--labels", help="Labels sidecar to show with an episode (labels v1)."),
        ] = None,
        session: Annotated[
            Path | None,
            typer.Option(
                "--session",
                help="For episodes of format 1.0: their raw session folder, to draw the raw "
                "tracker samples beside the fused poses (those far off them in red). Episodes of "
                "format 1.1 record fusion's decision on every sample and are drawn without it.",
            ),
        ] = None,
        tokenizer: Annotated[
            Path | None,
            typer.Option(
                "--tokenizer",
                metavar="CKPT",
                help="Tokenizer checkpoint: show each shard sample's decoded action tokens.",
            ),
        ] = None,
        json_out: Annotated[
            bool,
            typer.Option(
                "--json",
                help="Print the account (rows, dropped, a foreign MCAP's channels) on stdout.",
            ),
        ] = False,
        web_port: Annotated[int, typer.Option(help="Port of the web viewer (--web).")] = 9090,
        grpc_port: Annotated[
            int, typer.Option(help="Port of the gRPC data server (--web).")
        ] = 9876,
    ) -> None:
        decode_tokens = None
        save = save or save_old
        if save is not None:
            writable_file(save, "recording (.rrd)")
        source = open_source(path, labels, session)
        if tokenizer is not None:
            if load_decoder is None:
                fail("--tokenizer: this command was built without the tokenizer; run `umi view`")
            if source.kind != "shards":
                console.print("[yellow]note[/] --tokenizer only applies to shard folders")
            else:
                decode_tokens = load_decoder(tokenizer)
        if web:
            if save is not None:
                _report(
                    save_rrd(
                        path, save, labels=labels, decode_tokens=decode_tokens, session=session
                    )
                )
            serve(source, decode_tokens, web_port, grpc_port, json_out=json_out)
            return
        if save is None and has_display():
            exe = _rerun_executable()
            rec = new_recording(source)
            # rr.spawn: RecordingStream.spawn takes no executable_path (rerun 0.46).
            rr.spawn(executable_path=exe, default_blueprint=source.blueprint, recording=rec)
            summary = log_source(rec, source, decode_tokens)
            rec.flush()
            _report(summary, json_out)
            _exit(summary)
        out = save if save is not None else default_rrd_path(path)
        if save is None:
            writable_file(out, "recording")
        with console.status(f"logging {path} ..."):
            summary = save_rrd(
                path, out, labels=labels, decode_tokens=decode_tokens, session=session
            )
        _report(summary, json_out)
        if save is None:
            console.print(f"no display: saved [bold]{out}[/]; open it with `rerun {out}`")
        _exit(summary)

    view_command.__doc__ = HELP  # typer shows the docstring as the command's help
    return view_command


view_command = make_view_command()

app = typer.Typer(add_completion=False, help="Browse episodes, raw sessions and shards in Rerun.")


@app.callback()
def _main() -> None:
    """Browse episodes, raw sessions and shards in Rerun."""


app.command("view")(view_command)

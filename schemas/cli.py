"""What every stage's command line shares, so that all of them behave alike.

- ``console`` (stderr: diagnostics, progress, errors) and ``out`` (stdout: results; with ``--json``
  only machine-readable output goes there).
- Exit codes: ``EXIT_OK`` 0 done; ``EXIT_FAILED`` 1 the run completed but some items failed or were
  rejected; ``EXIT_USAGE`` 2 bad input or usage; ``EXIT_BUG`` 70 (sysexits' EX_SOFTWARE) an
  unexpected exception, which is a bug and is reported with its traceback.
- ``fail(message)``: print ``error: message`` on stderr and exit 2.
- ``@user_errors`` on a command: a :class:`schemas.errors.UserError` (or an ``OSError``: a path that
  cannot be read or written) becomes ``fail(str(exc))``; any other exception becomes exit 70.
- ``LabelsDirOption``: ``--labels-dir DIR``, the one spelling of where labels sidecars are read
  (``LabelsUrlOption``: the same, where the folder may be a URL, ``schemas.storage``).
- ``StorageOptionsOption``: ``--storage-options JSON``, fsspec options for URL inputs and outputs.
- ``ExecutorOption``, ``RayAddressOption``: ``--executor local|ray`` and ``--ray-address ADDR`` of
  the batch commands (``schemas.executor``), spelt alike wherever work is spread over workers.
- ``progress_bar``: one rich progress bar per named task, driven by ``(name, done, total)``
  (``total`` 0: not known yet).
"""

from __future__ import annotations

import functools
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, NoReturn, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)

from schemas.errors import UserError
from schemas.executor import ExecutorKind

__all__ = [
    "EXIT_OK",
    "EXIT_FAILED",
    "EXIT_USAGE",
    "EXIT_BUG",
    "console",
    "out",
    "fail",
    "user_errors",
    "progress_bar",
    "LabelsDirOption",
    "ExecutorOption",
    "RayAddressOption",
    "LabelsUrlOption",
    "StorageOptionsOption",
]

# Options every stage that reads labels spells alike (README, "One grammar across the stages").
LabelsDirOption = Annotated[
    Path | None,
    typer.Option(
        "--labels-dir",
        metavar="DIR",
        help="Folder of DIR/{episode_id}.labels.json (default: beside each episode).",
    ),
]
ExecutorOption = Annotated[
    ExecutorKind,
    typer.Option(
        "--executor",
        # "\\[": rich would read "[ray]" as markup and drop it.
        help="Where the tasks run: local (--jobs processes on this machine) or ray (--jobs tasks "
        "at a time on Ray; pip install 'umi-pipeline\\[ray]'). Outputs are the same byte for byte.",
    ),
]
RayAddressOption = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        metavar="ADDR",
        show_default=False,
        help="With --executor ray: the cluster to join (auto: the one this machine is part of; "
        "or HOST:PORT). Default: start a Ray on this machine with --jobs CPUs.",
    ),
]

LabelsUrlOption = Annotated[
    str | None,
    typer.Option(
        "--labels-dir",
        metavar="DIR|URL",
        help="Folder (or URL: s3://...) of DIR/{episode_id}.labels.json (default: beside each "
        "episode).",
    ),
]

StorageOptionsOption = Annotated[
    str | None,
    typer.Option(
        "--storage-options",
        metavar="JSON",
        help='fsspec options for URL inputs and outputs, e.g. \'{"endpoint_url": '
        '"http://127.0.0.1:9000"}\' (default: the AWS_* environment variables).',
    ),
]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_BUG = 70

# soft_wrap: a message or a result and the paths in it stay on one line, whatever the terminal's
# width (a log or a grep must find a path whole); tables still fit the width.
console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

# What a command raises on purpose: exits with a code, Ctrl-C, usage errors (typer.BadParameter and
# the like derive from the ClickException of the click that typer runs on, its own copy today).
_CLICK_EXCEPTION: type[Exception] = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException"
)
_PASS_THROUGH: tuple[type[Exception], ...] = (typer.Exit, typer.Abort, _CLICK_EXCEPTION)

P = ParamSpec("P")
R = TypeVar("R")


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """``error: message`` on stderr, then exit ``code`` (2: bad input or usage)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code)


def user_errors(command: Callable[P, R]) -> Callable[P, R]:
    """Run a command so that bad input exits 2 with one message and a bug exits 70 with a trace."""

    @functools.wraps(command)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except _PASS_THROUGH:
            raise  # exits and usage errors: typer and click report them and pick the code
        except UserError as exc:
            fail(str(exc))
        except OSError as exc:  # a path the user gave that cannot be read or written
            fail(str(exc))
        except Exception:
            traceback.print_exc(file=sys.stderr)
            console.print(
                "[bold red]error:[/] an unexpected error (a bug, not bad input): please report "
                "it with the traceback above",
                highlight=False,
            )
            raise typer.Exit(EXIT_BUG) from None

    return run


@contextmanager
def progress_bar(console: Console = console) -> Iterator[Callable[[str, int, int], None]]:
    with Progress(
        TextColumn("{task.description:>14}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as bar:
        tasks: dict[str, TaskID] = {}
        lock = threading.Lock()  # stages report from their worker threads too

        def update(name: str, done: int, total: int) -> None:
            with lock:
                if name not in tasks:
                    tasks[name] = bar.add_task(name, total=total or None)
                bar.update(tasks[name], completed=done, total=total or None)

        yield update

"""Where a batch command's tasks run: here, in a process pool (``local``), or on Ray (``ray``).

``umi ingest`` (a task per session), ``umi qc detect`` (a task per episode) and ``umi shard`` (a
task per group of episodes) hand their work to :class:`Executor` and consume what comes back the
same way whichever runs it, so the progress bar, the summary table and every output byte are the
same. What both executors promise:

- **A bounded window.** At most ``ExecutorOptions.in_flight`` tasks (default ``2 * jobs``) are
  submitted and not yet handed back; the next item is taken from the iterable only when one comes
  back. The driver holds a window's worth of tasks and results, never the whole batch.
- **Results in a chosen order.** ``map(..., ordered=True)`` yields in the items' order (finished
  tasks wait, inside the window, for the ones before them); else as they finish.
- **A result or a reason for every item.** A task that raises yields :class:`TaskFailed` with
  ``lost=False`` and the exception (the caller turns it into its failure record, or re-raises what
  must stop the run); a task whose worker process died is run again, up to ``max_retries`` times,
  then yields ``TaskFailed(lost=True)``. The driver itself never crashes for either.
- **Progress from inside a task.** A task gets a ``report(*args)`` callable; each call reaches the
  driver's ``progress(*args)`` (through a manager queue or a small Ray actor).

``local`` with one job runs each task in this process. ``local`` with ``jobs > 1`` is a spawned
process pool; a worker that dies breaks the pool, so the pool is replaced and every task that was
in it is run again (each counts the attempt). ``ray`` starts a local Ray with ``num_cpus=jobs``
(on loopback: a Ray started here serves this machine alone), or joins ``ray_address`` (``auto``:
the cluster this machine belongs to; every node needs this package installed); a Ray already
started in this process (a test, a notebook) is used as it is. Each task asks for one CPU; Ray
retries a task whose worker died (``max_retries``), never one that raised (that would fail again).
Tasks and their results travel between processes as Python objects, as the process pool's do;
nothing written to disk is pickled.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from types import TracebackType
from typing import Any, Generic, Literal, TypeVar

from schemas.errors import MissingExtra, UserError

__all__ = [
    "EXECUTORS",
    "DEFAULT_MAX_RETRIES",
    "ExecutorKind",
    "ExecutorOptions",
    "Executor",
    "Report",
    "TaskFailed",
]

T = TypeVar("T")
R = TypeVar("R")

ExecutorKind = Literal["local", "ray"]
EXECUTORS: tuple[ExecutorKind, ...] = ("local", "ray")
DEFAULT_MAX_RETRIES = 3
# How often the driver looks for progress messages while it waits for tasks.
_POLL_S = 0.2

# What a task calls to show progress; its arguments reach the driver's ``progress`` unchanged.
Report = Callable[..., None]


@dataclass(frozen=True)
class ExecutorOptions:
    """``--executor``, ``--ray-address`` and ``--jobs`` of a batch command."""

    kind: ExecutorKind = "local"
    jobs: int = 1
    ray_address: str | None = None  # None: start a local Ray; "auto": join this machine's cluster
    max_retries: int = DEFAULT_MAX_RETRIES
    window: int = 0  # tasks in flight at most; 0: 2 * jobs

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise UserError(
                f"--executor: expected one of {', '.join(EXECUTORS)}, got {self.kind!r}"
            )
        if self.jobs < 1:
            raise UserError(f"--jobs must be at least 1, got {self.jobs}")
        if self.ray_address is not None and self.kind != "ray":
            raise UserError("--ray-address needs --executor ray")
        if self.max_retries < 0 or self.window < 0:
            raise UserError("max_retries and window must not be negative")

    @property
    def in_flight(self) -> int:
        """Tasks submitted and not yet handed back, at most."""
        return self.window or 2 * self.jobs

    @property
    def in_process(self) -> bool:
        """Whether tasks run in this process (local, one job)."""
        return self.kind == "local" and self.jobs <= 1


@dataclass(frozen=True)
class TaskFailed:
    """An item whose task gave no result: it raised (``lost=False``, ``error`` is the exception), or
    its worker process died on every attempt (``lost=True``)."""

    reason: str
    lost: bool
    error: BaseException | None = None

    @classmethod
    def raised(cls, exc: BaseException) -> TaskFailed:
        return cls(f"unexpected {type(exc).__name__}: {exc}", lost=False, error=exc)

    @classmethod
    def worker_died(cls, attempts: int, detail: str = "") -> TaskFailed:
        why = f"its worker process died on each of {attempts} attempt(s)"
        return cls(f"{why}: {detail}" if detail else why, lost=True)


class _Window(Generic[T, R]):
    """The items of one ``map``: which may be submitted now, and which results may be yielded."""

    def __init__(self, items: Iterable[T], size: int, ordered: bool) -> None:
        self._items = enumerate(items)
        self._size, self._ordered = size, ordered
        self._held: dict[int, tuple[T, R | TaskFailed]] = {}  # finished, waiting for their turn
        self._next = 0
        self.in_flight = 0
        self.exhausted = False

    def take(self) -> Iterator[tuple[int, T]]:
        """Items to submit now: while fewer than the window are out (finished ones waiting for
        their turn count: they are held here)."""
        while not self.exhausted and self.in_flight + len(self._held) < self._size:
            nxt = next(self._items, None)
            if nxt is None:
                self.exhausted = True
                return
            self.in_flight += 1
            yield nxt

    def finish(self, index: int, item: T, result: R | TaskFailed) -> list[tuple[T, R | TaskFailed]]:
        """Record a finished task; the results that may be yielded now."""
        self.in_flight -= 1
        if not self._ordered:
            return [(item, result)]
        self._held[index] = (item, result)
        ready = []
        while self._next in self._held:
            ready.append(self._held.pop(self._next))
            self._next += 1
        return ready


def _no_report(*_args: object) -> None:
    pass


class _QueueReport:
    """A task's ``report`` in a process pool: puts its arguments on a manager queue."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue

    def __call__(self, *args: object) -> None:
        self.queue.put(args)


class _ActorReport:
    """A task's ``report`` on Ray: hands its arguments to the driver's progress actor."""

    def __init__(self, box: Any) -> None:
        self.box = box

    def __call__(self, *args: object) -> None:
        # Waits for the actor to have it: what a task reported is there before its result.
        import_ray().get(self.box.put.remote(args))


class _ProgressBox:
    """The progress actor: collects ``report`` calls until the driver drains them."""

    def __init__(self) -> None:
        self.items: list[tuple[object, ...]] = []

    def put(self, item: tuple[object, ...]) -> None:
        self.items.append(item)

    def drain(self) -> list[tuple[object, ...]]:
        items, self.items = self.items, []
        return items


def _call(fn: Callable[[T, Report], R], item: T, report: Report) -> R:
    return fn(item, report)


def import_ray() -> Any:
    """The ``ray`` module, or :class:`MissingExtra` naming the extra that installs it."""
    try:
        return importlib.import_module("ray")
    except ImportError as exc:
        raise MissingExtra("--executor ray", "ray", "ray") from exc


class Executor:
    """Runs tasks as :class:`ExecutorOptions` says; a context manager (the pool, or the Ray it
    started, is shut down on exit). ``progress(*args)`` receives every task's ``report``."""

    def __init__(
        self, options: ExecutorOptions, progress: Callable[..., None] | None = None
    ) -> None:
        self.options = options
        self.progress = progress
        self._pool: ProcessPoolExecutor | None = None
        self._manager: Any = None
        self._queue: Any = None
        self._ray: Any = None
        self._owns_ray = False
        self._box: Any = None

    def __enter__(self) -> Executor:
        try:
            if self.options.kind == "ray":
                self._start_ray()
            elif not self.options.in_process and self.progress is not None:
                # Spawned, as the pool's workers are (see _map_pool).
                self._manager = get_context("spawn").Manager()
                self._queue = self._manager.Queue()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._manager is not None:
            self._manager.shutdown()
            self._manager = None
        if self._ray is not None:
            if self._box is not None:
                self._ray.kill(self._box)
                self._box = None
            if self._owns_ray:
                self._ray.shutdown()
            self._ray = None

    def _start_ray(self) -> None:
        if self.options.ray_address is None:
            # Read when ray is imported: a local Ray then binds its services to loopback (as Ray
            # does on macOS and Windows), not to the machine's network address.
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        ray = import_ray()
        self._ray = ray
        if not ray.is_initialized():
            if self.options.ray_address is None:
                ray.init(address="local", num_cpus=self.options.jobs, include_dashboard=False)
            else:
                ray.init(address=self.options.ray_address)
            self._owns_ray = True
        if self.progress is not None:
            self._box = ray.remote(num_cpus=0)(_ProgressBox).remote()

    def map(
        self, fn: Callable[[T, Report], R], items: Iterable[T], *, ordered: bool = False
    ) -> Iterator[tuple[T, R | TaskFailed]]:
        """``(item, fn(item, report) or TaskFailed)`` for every item (module docstring). ``fn``
        must be a module-level function (it is imported by name in the workers)."""
        window: _Window[T, R] = _Window(items, self.options.in_flight, ordered)
        if self.options.kind == "ray":
            return self._map_ray(fn, window)
        if self.options.in_process:
            return self._map_here(fn, window)
        return self._map_pool(fn, window)

    def _map_here(self, fn: Callable[[T, Report], R], window: _Window[T, R]) -> Iterator[Any]:
        report = self.progress or _no_report
        while True:
            taken = list(window.take())
            if not taken:
                return
            for index, item in taken:
                result: R | TaskFailed
                try:
                    result = fn(item, report)
                except Exception as exc:  # noqa: BLE001 - every item gets a result or a reason
                    result = TaskFailed.raised(exc)
                yield from window.finish(index, item, result)

    def _drain_queue(self) -> None:
        if self._queue is None or self.progress is None:
            return
        while not self._queue.empty():
            self.progress(*self._queue.get())

    def _map_pool(self, fn: Callable[[T, Report], R], window: _Window[T, R]) -> Iterator[Any]:
        report: Report = _QueueReport(self._queue) if self._queue is not None else _no_report
        futures: dict[Future[R], tuple[int, T, int]] = {}  # -> (index, item, attempt)
        again: list[tuple[int, T, int]] = []  # in a pool that broke: run in a fresh one
        timeout = _POLL_S if self._queue is not None else None
        while True:
            if self._pool is None:
                # Spawned, not forked: forking a process that already runs decoder and BLAS
                # threads can leave a child holding a lock no thread will release.
                self._pool = ProcessPoolExecutor(self.options.jobs, mp_context=get_context("spawn"))
            for index, item, attempt in again:
                futures[self._pool.submit(fn, item, report)] = (index, item, attempt)
            again = []
            for index, item in window.take():
                futures[self._pool.submit(fn, item, report)] = (index, item, 1)
            if not futures:
                return
            done, _ = wait(futures, timeout=timeout, return_when=FIRST_COMPLETED)
            self._drain_queue()
            broken = any(isinstance(f.exception(), BrokenProcessPool) for f in done)
            if broken:
                # Every task of a broken pool fails with it: collect them all before a new pool.
                done = set(futures)
                wait(done)
            for f in done:
                index, item, attempt = futures.pop(f)
                exc = f.exception()
                result: R | TaskFailed
                if isinstance(exc, BrokenProcessPool):
                    if attempt <= self.options.max_retries:
                        again.append((index, item, attempt + 1))
                        continue
                    result = TaskFailed.worker_died(attempt, str(exc))
                elif exc is not None:
                    result = TaskFailed.raised(exc)
                else:
                    result = f.result()
                yield from window.finish(index, item, result)
            if broken:
                self._pool.shutdown(wait=True)
                self._pool = None

    def _drain_box(self) -> None:
        if self._box is None or self.progress is None:
            return
        for args in self._ray.get(self._box.drain.remote()):
            self.progress(*args)

    def _map_ray(self, fn: Callable[[T, Report], R], window: _Window[T, R]) -> Iterator[Any]:
        ray = self._ray
        errors = importlib.import_module("ray.exceptions")
        report: Report = _ActorReport(self._box) if self._box is not None else _no_report
        refs: dict[Any, tuple[int, T]] = {}
        fn_ref = ray.put(fn)  # shipped once, not with every task
        remote = ray.remote(_call).options(
            num_cpus=1,
            max_retries=self.options.max_retries,
            retry_exceptions=False,
            # Named after the function: what Ray's tools (and the worker's process title) show.
            name=getattr(fn, "__name__", "task"),
        )
        while True:
            for index, item in window.take():
                refs[remote.remote(fn_ref, item, report)] = (index, item)
            if not refs:
                self._drain_box()
                return
            ready, rest = ray.wait(list(refs), num_returns=1, timeout=_POLL_S)
            if ready and rest:  # take every other one that is done too, without waiting
                more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
                ready += more
            self._drain_box()
            for ref in ready:
                index, item = refs.pop(ref)
                result: R | TaskFailed
                try:
                    result = ray.get(ref)
                except errors.RayTaskError as exc:  # the task raised: the exception it raised
                    cause = exc.cause if isinstance(exc.cause, BaseException) else exc
                    result = TaskFailed.raised(cause)
                except errors.RayError as exc:  # its worker (or node) died on every attempt
                    result = TaskFailed.worker_died(
                        self.options.max_retries + 1, type(exc).__name__
                    )
                yield from window.finish(index, item, result)

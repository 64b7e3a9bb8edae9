"""Helpers that keep a benchmark's floor as parallel as the code it is compared with.

- :class:`PeakThreads`: the most OS threads this process ran at once while a block ran (FFmpeg's
  and OpenCV's worker threads included), sampled from ``/proc/self/status``; what each side of a
  ratio actually did, for the JSON (``floor_threads``, ``measured_threads``);
- :func:`in_thread`: an iterator run in its own thread, a bounded queue ahead of its consumer
  (a floor's one-thread-per-camera decode, written here and not taken from the pipeline);
- :func:`ordered_map`: ``fn`` over a stream in ``threads`` threads, order kept (a baseline's
  threaded sample decode);
- :func:`spread`: min / median / max of repeated figures.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

_STATUS = Path("/proc/self/status")


def os_threads() -> int | None:
    """OS threads of this process now (None where /proc is not there)."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class PeakThreads:
    """``with PeakThreads() as p: ...``; then ``p.peak``: the most OS threads seen at once, the
    sampler's own thread not counted, and ``p.added``: that minus the threads there were before
    the block (the threads the block started; leftovers of earlier blocks are in ``peak`` only);
    both None where /proc is not there."""

    def __init__(self, every_s: float = 0.005):
        self.every_s = every_s
        self.peak: int | None = None
        self.before: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self) -> None:
        while True:
            n = os_threads()
            if n is not None:
                self.peak = max(self.peak or 0, n - 1)
            if self._stop.wait(self.every_s):
                return

    @property
    def added(self) -> int | None:
        if self.peak is None or self.before is None:
            return None
        return max(0, self.peak - self.before)

    def __enter__(self) -> PeakThreads:
        self.before = os_threads()
        self._thread = threading.Thread(target=self._sample, name="peak-threads", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        assert self._thread is not None
        self._thread.join()


Peak = tuple[int | None, int | None]  # (PeakThreads.peak, PeakThreads.added)


def peak_of(values: Iterable[Peak]) -> dict:
    """The most OS threads at once over several blocks, and the most any block started."""
    values = list(values)
    peaks = [p for p, _ in values if p is not None]
    added = [a for _, a in values if a is not None]
    return {
        "peak_os_threads": max(peaks) if peaks else None,
        "added_os_threads": max(added) if added else None,
    }


_END = object()


def in_thread(items: Iterable, depth: int = 8) -> Iterator:
    """``items`` produced in a daemon thread, at most ``depth`` ahead; errors re-raised here.

    The thread starts at the call, as ``shard.prefetch``'s do: two streams made in turn decode
    together from their first frame."""
    q: queue.Queue = queue.Queue(maxsize=depth)

    def produce() -> None:
        try:
            for x in items:
                q.put((None, x))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the consumer
            q.put((exc, None))
            return
        q.put((None, _END))

    threading.Thread(target=produce, daemon=True).start()
    return _consume(q)


def _consume(q: queue.Queue) -> Iterator:
    while True:
        exc, x = q.get()
        if exc is not None:
            raise exc
        if x is _END:
            return
        yield x


def ordered_map(fn: Callable, src: Iterable, threads: int, ahead: int | None = None) -> Iterator:
    """``map(fn, src)`` with ``threads`` calls at once (at most ``ahead`` in flight), in order."""
    if threads <= 1:
        yield from map(fn, src)
        return
    ahead = ahead or 4 * threads
    with ThreadPoolExecutor(threads, thread_name_prefix="baseline") as pool:
        pending: deque = deque()
        for x in src:
            pending.append(pool.submit(fn, x))
            if len(pending) >= ahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def spread(values: Iterable[float]) -> dict:
    """min / median / max / n of repeated figures."""
    xs = sorted(float(v) for v in values)
    if not xs:
        return {"n": 0}
    n = len(xs)
    median = xs[n // 2] if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2
    return {"min": xs[0], "median": median, "max": xs[-1], "n": n}

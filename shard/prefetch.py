"""Run an iterator in a background thread, a bounded queue ahead of its consumer.

Each camera's stream (MCAP read, H.264 decode, RGB conversion, resize) runs in its own thread,
the JPEG encoding of the frames in one more, while the writer tars: PyAV and OpenCV release the
GIL, so the work overlaps on several cores. The thread starts when :func:`prefetched` is called,
not at the first ``next``: two streams made one after the other start decoding together, and a
stream made ahead of its turn has its first items ready when the turn comes. Errors in the
producer are raised in the consumer; closing the consumer (or dropping it) stops the producer.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")
_END = object()


class _Raised:
    def __init__(self, exc: BaseException):
        self.exc = exc


def _put(q: queue.Queue, stop: threading.Event, x) -> bool:
    while not stop.is_set():
        try:
            q.put(x, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _produce(items: Iterable, q: queue.Queue, stop: threading.Event) -> None:
    # A function of the queue and the flag, not a method: a thread holding its consumer would
    # keep a dropped consumer alive, and with it the thread.
    try:
        for x in items:
            if not _put(q, stop, x):
                return
    except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
        _put(q, stop, _Raised(exc))
        return
    finally:
        close = getattr(items, "close", None)
        if close is not None:  # a generator's files and decoders go now, not at collection
            close()
    _put(q, stop, _END)


class Prefetched(Generic[T]):
    """``items`` produced in a daemon thread, at most ``depth`` ahead (see the module docstring)."""

    def __init__(self, items: Iterable[T], depth: int = 8):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=_produce, args=(items, self._q, self._stop), name="prefetch", daemon=True
        )
        self._thread.start()

    def __iter__(self) -> Iterator[T]:
        return self

    def __next__(self) -> T:
        if self._done:
            raise StopIteration
        x = self._q.get()
        if x is _END:
            self.close()
            raise StopIteration
        if isinstance(x, _Raised):
            self.close()
            raise x.exc
        return x

    def close(self) -> None:
        """Stop the producer (it ends at its next item) and wait for it."""
        self._done = True
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

    def __del__(self) -> None:
        self._stop.set()


def prefetched(items: Iterable[T], depth: int = 8) -> Prefetched[T]:
    """``items``, produced in their own thread from now on, at most ``depth`` ahead."""
    return Prefetched(items, depth)

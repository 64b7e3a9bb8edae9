"""shard.prefetch: a producer thread that starts at once, hands on errors, and stops when dropped."""

from __future__ import annotations

import gc
import threading

import pytest

from shard.prefetch import prefetched

WAIT_S = 30  # only so that a broken producer fails the test instead of hanging it


def _counting(n: int, started: threading.Event, ended: threading.Event, produced: list):
    started.set()
    try:
        for i in range(n):
            produced.append(i)
            yield i
    finally:
        ended.set()


def test_the_producer_starts_before_the_first_item_is_asked_for():
    started, ended, produced = threading.Event(), threading.Event(), []
    items = prefetched(_counting(5, started, ended, produced), depth=8)
    assert started.wait(WAIT_S)  # no next() yet
    assert ended.wait(WAIT_S)  # five items fit in the queue: the producer ran to its end
    assert produced == [0, 1, 2, 3, 4]
    assert list(items) == [0, 1, 2, 3, 4]
    assert list(items) == []  # exhausted stays exhausted


def test_two_streams_made_in_turn_run_at_once():
    a_started, b_started = threading.Event(), threading.Event()
    a = prefetched(_counting(3, a_started, threading.Event(), []))
    b = prefetched(_counting(3, b_started, threading.Event(), []))
    assert a_started.wait(WAIT_S) and b_started.wait(WAIT_S)
    assert list(zip(a, b, strict=True)) == [(0, 0), (1, 1), (2, 2)]


def test_a_producer_error_is_raised_in_the_consumer_after_the_items_before_it():
    def failing():
        yield 1
        raise ValueError("frame 2 is damaged")

    items = prefetched(failing())
    assert next(items) == 1
    with pytest.raises(ValueError, match="frame 2 is damaged"):
        next(items)
    with pytest.raises(StopIteration):
        next(items)


def test_close_stops_a_producer_that_is_ahead_of_its_consumer():
    started, ended, produced = threading.Event(), threading.Event(), []
    items = prefetched(_counting(10_000, started, ended, produced), depth=2)
    assert next(items) == 0
    items.close()
    assert ended.is_set()  # close() waits for the producer, whose generator was closed
    assert len(produced) < 10_000


def test_dropping_an_unread_stream_stops_its_producer():
    started, ended, produced = threading.Event(), threading.Event(), []
    items = prefetched(_counting(10_000, started, ended, produced), depth=2)
    assert started.wait(WAIT_S)
    del items
    gc.collect()
    assert ended.wait(WAIT_S)
    assert len(produced) < 10_000

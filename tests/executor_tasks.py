"""Task functions for tests/test_ray_executor.py, in a module of light imports: a spawned pool
worker imports it to run them, and Ray's workers get it by value."""

from __future__ import annotations

import os
import time
from pathlib import Path


def sleep_until_killed(marker: Path, _report) -> int:
    """First attempt: write its pid into ``marker`` and wait to be killed; a retry finds the
    marker and returns its own pid. A marker named ``quick*``: return at once."""
    if marker.exists() or marker.name.startswith("quick"):
        return os.getpid()
    tmp = marker.with_suffix(".tmp")
    tmp.write_text(str(os.getpid()))
    tmp.replace(marker)  # whole, or not there: the killer never reads half a pid
    time.sleep(60)
    return -1


def double(x: int, report) -> int:
    report("doubled", x)
    if x == 5:
        raise ValueError("five is not allowed")
    return 2 * x

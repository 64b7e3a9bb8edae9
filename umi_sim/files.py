"""Small file helpers shared by the simulator's writers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas.atomic import write_text_atomic


def as_list(T: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 12) for v in row] for row in T]


def write_json(path: Path, doc) -> None:
    write_text_atomic(path, json.dumps(doc, indent=2, sort_keys=False) + "\n")

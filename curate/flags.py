"""QC flags and the detector registry.

A flag says what is wrong with which frames of an episode: ``detector`` (the registry name),
``reason`` (a sentence a person can act on), ``frame_start``/``frame_end`` (half-open episode frame
indices, ``schemas.episode_read``), ``severity`` (``error``: do not train on these frames;
``warning``: review), ``value`` (the measurement that tripped it, in the unit the reason names).

Two kinds of detector:
- episode detectors ``fn(view: EpisodeView) -> list[Flag]`` (registered with :func:`episode_detector`);
- catalog detectors ``fn(features: dict[episode_id, dict]) -> dict[episode_id, list[Flag]]``
  (:func:`catalog_detector`), which compare episodes with each other from the small per-episode
  ``features`` (fingerprints, width span...) that :func:`features` computes, so that a new episode is
  checked against those stored from earlier runs without opening them again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

# One home for runs of a mask (schemas.qc); curate's detectors take it from here.
from schemas.qc import FLAG_NAMES
from schemas.qc import runs as runs

ERROR, WARNING = "error", "warning"


@dataclass(frozen=True)
class Flag:
    detector: str
    reason: str
    frame_start: int
    frame_end: int
    severity: str = ERROR
    value: float = float("nan")

    def as_dict(self) -> dict:
        return asdict(self)


EPISODE_DETECTORS: dict[str, Callable] = {}
CATALOG_DETECTORS: dict[str, Callable] = {}
FEATURES: dict[str, Callable] = {}
NEEDS_IMAGES: set[str] = set()


def _known(name: str) -> str:
    # One vocabulary with ingest's qc_flags: a new detector's name is added to schemas.qc first.
    if name not in FLAG_NAMES:
        raise ValueError(f"detector {name!r} is not a QC flag name of schemas.qc.FLAG_NAMES")
    return name


def episode_detector(name: str, images: bool = False):
    _known(name)

    def register(fn):
        EPISODE_DETECTORS[name] = fn
        if images:
            NEEDS_IMAGES.add(name)
        return fn

    return register


def catalog_detector(name: str):
    _known(name)

    def register(fn):
        CATALOG_DETECTORS[name] = fn
        return fn

    return register


def feature(name: str, images: bool = False):
    """Register a per-episode feature function ``fn(view) -> JSON-able value``."""

    def register(fn):
        FEATURES[name] = fn
        if images:
            NEEDS_IMAGES.add(name)
        return fn

    return register


def merge_close(spans: list[tuple[int, int]], gap: int) -> list[tuple[int, int]]:
    """Join spans separated by fewer than ``gap`` frames (one fault, not many)."""
    out: list[list[int]] = []
    for s, e in sorted(spans):
        if out and s - out[-1][1] < gap:
            out[-1][1] = max(out[-1][1], e)
        else:
            out.append([s, e])
    return [(s, e) for s, e in out]

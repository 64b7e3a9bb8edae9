"""Where sidecars go, which records a person touched, and writing only what changed.

Default location: beside the episode (``schemas.labels.labels_path_for``); with a labels folder,
``DIR/{episode_id}.labels.json``. A record is *human-edited* when its provenance names a person
(``schemas.labels.Provenance.by_person``): stages refuse to overwrite such records unless forced.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from schemas.labels import Clip, LabelsDocument, Step, labels_path_for, save_labels

__all__ = ["episode_paths", "labels_target", "human_edited", "write_labels"]


def episode_paths(paths: list[Path]) -> list[Path]:
    """EPISODE.mcap paths and folders of ``*.mcap`` (sorted), in the order given, each once."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        found = sorted(p.glob("*.mcap")) if p.is_dir() else [p]
        out += [f for f in found if f not in out]
    return out


def labels_target(episode: Path, labels_dir: Path | None, episode_id: str | None = None) -> Path:
    if labels_dir is None:
        return labels_path_for(episode)
    return Path(labels_dir) / f"{episode_id or Path(episode).stem}.labels.json"


def human_edited(doc: LabelsDocument, kinds: tuple[str, ...] = ("clips", "steps")) -> list[str]:
    """Ids of the records of ``kinds`` that a person edited."""
    out: list[str] = []
    if "clips" in kinds:
        out += _touched(doc.clips)
    if "steps" in kinds:
        out += _touched(doc.steps)
    return out


def _touched(records: Sequence[Clip | Step]) -> list[str]:
    return [
        r.clip_id if isinstance(r, Clip) else r.step_id
        for r in records
        if r.provenance is not None and r.provenance.by_person
    ]


def write_labels(path: Path, doc: LabelsDocument) -> bool:
    """Validate and write atomically, unless the file already holds these bytes; True if written."""
    path = Path(path)
    if path.exists() and path.read_text(encoding="utf-8") == doc.dumps():
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    save_labels(path, doc)
    return True

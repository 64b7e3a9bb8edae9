"""Where sidecars go, which records a person touched, and writing only what changed.

Default location: beside the episode (``schemas.labels.labels_path_for``); with a labels folder,
``DIR/{episode_id}.labels.json``. A record is *human-edited* when its provenance names a person
(``labeler`` ``human``, a ``reviewer``) or lists ``edited_fields``: stages refuse to overwrite such
records unless forced.
"""

from __future__ import annotations

import json
from pathlib import Path

from schemas.labels import labels_path_for, save_labels

__all__ = ["episode_paths", "labels_target", "human_edited", "write_labels", "serialize"]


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


def _touched(rec: dict) -> bool:
    prov = rec.get("provenance") or {}
    return bool(prov.get("edited_fields")) or prov.get("labeler") == "human" or "reviewer" in prov


def human_edited(doc: dict, kinds: tuple[str, ...] = ("clips", "steps")) -> list[str]:
    """Ids of the records of ``kinds`` that a person edited."""
    out = []
    for kind in kinds:
        key = "clip_id" if kind == "clips" else "step_id"
        out += [str(r.get(key)) for r in doc.get(kind, []) if isinstance(r, dict) and _touched(r)]
    return out


def serialize(doc: dict) -> str:
    """Exactly the text ``save_labels`` writes."""
    return json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def write_labels(path: Path, doc: dict) -> bool:
    """Validate and write atomically, unless the file already holds these bytes; True if written."""
    path = Path(path)
    if path.exists() and path.read_text(encoding="utf-8") == serialize(doc):
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    save_labels(path, doc)
    return True

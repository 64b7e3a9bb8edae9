"""``umi annotate`` on episodes or a labels folder behind URLs (``s3://``; ``schemas.storage``).

The episodes (and the sidecars already beside them) are downloaded into a scratch folder, the
stage runs on the local copies, and then the sidecars it wrote go back: beside the remote
episodes, or into the remote ``--labels-dir``. Each sidecar is one upload, and only one whose bytes
the store does not already hold, so a re-run that changes nothing uploads nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from schemas.storage import is_remote, local_folder, local_inputs, location, push, push_back

SIDECARS = "*.labels.json"
T = TypeVar("T")


def with_storage(
    episodes: Sequence[str],
    labels_dir: str | None,
    options: Mapping[str, Any],
    run: Callable[[list[Path], Path | None], T],
) -> T:
    """``run(local episode paths, local labels folder)``, then the sidecars pushed back."""
    local_eps = local_inputs(episodes, options, ("*.mcap", SIDECARS))
    labels_local = None
    if labels_dir is not None:
        labels_local = (
            local_folder(labels_dir, options, [SIDECARS])
            if is_remote(labels_dir)
            else Path(labels_dir)
        )
    result = run(local_eps, labels_local)
    if labels_dir is None:
        push_back(episodes, local_eps, options, ["{stem}.labels.json"])
    elif is_remote(labels_dir) and labels_local is not None:
        push(labels_local, location(labels_dir, options), only=[SIDECARS])
    return result

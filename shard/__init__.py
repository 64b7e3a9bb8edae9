"""shard stage: labelled episodes -> RDT2-layout WebDataset shards, and the training loader.

- :func:`run_shard` (``shard.run``): episodes / catalogs in, ``OUT/shard-%06d.tar`` (training),
  ``OUT/val/shard-%06d.tar`` (validation), ``instructions.json``, ``instructions_augmented.json``,
  ``stats.json`` and ``manifest.json`` out (``schemas/shard_format_v1.md``); deterministic,
  resumable, ``jobs`` processes.
- :func:`shard_episodes`: the same for the demo, an episodes folder and a labels folder.
- ``shard.loader``: the webdataset pipeline a trainer uses, and a map-style view for evaluation.
- ``shard.cli``: ``umi shard`` and ``umi bounds``.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from shard.inputs import InputError
from shard.run import ShardAccount, ShardOptions, run_shard

__all__ = ["InputError", "ShardAccount", "ShardOptions", "run_shard", "shard_episodes"]


def shard_episodes(
    episodes_dir: str | PathLike,
    labels_dir: str | PathLike | None,
    out_dir: str | PathLike,
    **options,
) -> ShardAccount:
    """Shard every episode in ``episodes_dir`` with labels from ``labels_dir`` (None: beside each
    episode) into ``out_dir``; ``options`` are :class:`ShardOptions` fields. Returns the account."""
    labels = None if labels_dir is None else Path(labels_dir)
    return run_shard([episodes_dir], out_dir, ShardOptions(labels_dir=labels, **options))

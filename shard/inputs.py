"""``umi shard``'s inputs: episodes found and filtered by :mod:`schemas.episode_inputs`, the one
finder every command that reads episodes uses; ``InputError`` is its error (bad usage or input,
exit code 2)."""

from __future__ import annotations

from schemas.episode_inputs import EpisodeInput, find_episodes, matches, parse_where, qc_errors
from schemas.episode_inputs import EpisodeInputError as InputError

__all__ = ["EpisodeInput", "InputError", "parse_where", "find_episodes", "matches", "qc_errors"]

"""``umi view``: browse episodes, raw sessions and shard folders in Rerun (stage package).

Imports ``schemas`` only. Entry points: :func:`viewer.api.save_rrd` (an .rrd and a summary of
what it holds), :data:`viewer.cli.view_command` / :func:`viewer.cli.make_view_command` (the typer
command). Entity paths and timelines are documented in :mod:`viewer.sink`, :mod:`viewer.episode`,
:mod:`viewer.session`, :mod:`viewer.shards` and :mod:`viewer.labels`.
"""

from viewer.api import ViewError, ViewSummary, open_source, save_rrd

__all__ = ["ViewError", "ViewSummary", "open_source", "save_rrd"]

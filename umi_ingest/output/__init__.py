"""What ingest writes for an episode: its MCAP v1 file and its row of QC metrics.

- :mod:`~umi_ingest.output.episode`: one planned episode's streams, merged in time order.
- :mod:`~umi_ingest.output.mcap_writer`: the episode MCAP writer (``schemas/mcap_episode_v1.md``).
- :mod:`~umi_ingest.output.qc`: per-episode quality metrics, the catalog's QC columns.
"""

"""umi_ingest stage: not implemented yet (see the open issues)."""

"""Curation: catalog queries, QC detectors and report, privacy (issue 7)."""

"""Contracts every stage shares: formats, versions, validation, pose conventions."""

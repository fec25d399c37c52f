"""Artifact schemas: declared once here, checked by every writer (before the rename that
publishes an artifact) and every reader (on open)."""

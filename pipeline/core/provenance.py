"""Who wrote a row: the installed somo-data version, for provenance columns and metadata."""

from __future__ import annotations

from importlib import metadata


def package_version(what: str) -> str:
    """``somo-data <installed version> <what>``, e.g. ``somo-data 0.1.0 augment/1``."""
    try:
        v = metadata.version("somo-data")
    except metadata.PackageNotFoundError:
        v = "unknown"
    return f"somo-data {v} {what}"

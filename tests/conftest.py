"""Shared test fixtures and the ``shared`` marker's skip (see ``shared_assets.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from shared_assets import SHARED_DIR, SKIP_REASON, shared_available, shared_hand_dir


def pytest_collection_modifyitems(config, items) -> None:
    """Tests marked ``shared`` skip with a reason when ``../shared`` is absent."""
    if shared_available():
        return
    skip = pytest.mark.skip(reason=SKIP_REASON)
    for item in items:
        if "shared" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` relative to the repository root (may not exist)."""
    return SHARED_DIR


@pytest.fixture(scope="session")
def shared_hand():
    """``shared_hand(name)`` → Path of a real hand folder; skips when ``../shared`` is absent."""
    return shared_hand_dir

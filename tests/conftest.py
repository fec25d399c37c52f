"""Shared test fixtures: where the real hand assets live (``../shared`` next to the repository)."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"
HANDS_DIR = SHARED_DIR / "assets" / "hands"
_SKIP_REASON = "../shared is absent: real hand assets not available"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` relative to the repository root (may not exist)."""
    return SHARED_DIR


def shared_hand_dir(name: str) -> Path:
    """Folder of real hand ``name`` under ``../shared/assets/hands``; skips the test if absent."""
    d = HANDS_DIR / name
    if not d.is_dir():
        pytest.skip(_SKIP_REASON)
    return d


@pytest.fixture(scope="session")
def shared_hand():
    """``shared_hand(name)`` → Path of a real hand folder; skips when ``../shared`` is absent."""
    return shared_hand_dir

"""Where the real hand and object assets live (``../shared`` next to the repository) and the one
way a test says it needs them: ``@needs_shared`` (the ``shared`` marker; ``conftest.py`` skips
marked tests with a reason when ``../shared`` is absent), or :func:`shared_hand_dir` inside a
fixture or test."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO.parent / "shared"
SHARED_HANDS = SHARED_DIR / "assets" / "hands"
SHARED_OBJECTS = SHARED_DIR / "assets" / "objects"
SKIP_REASON = "../shared is absent: real hand/object assets not available"

needs_shared = pytest.mark.shared


def shared_available() -> bool:
    return SHARED_HANDS.is_dir() and SHARED_OBJECTS.is_dir()


def require_shared() -> None:
    """Skip the calling test (or fixture) when ``../shared`` is absent."""
    if not shared_available():
        pytest.skip(SKIP_REASON)


def shared_hand_dir(name: str) -> Path:
    """Folder of real hand ``name`` under ``../shared/assets/hands``; skips the test if absent."""
    require_shared()
    d = SHARED_HANDS / name
    if not d.is_dir():
        pytest.skip(f"../shared/assets/hands has no {name!r}")
    return d

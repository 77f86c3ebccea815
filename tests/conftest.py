"""Shared fixtures. ``shared_data`` is the real annotation folder ``../shared/data``."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the repository; skips the test when it is absent."""
    if not (SHARED_DATA / "crosstask").is_dir() or not (SHARED_DATA / "coin").is_dir():
        pytest.skip(f"real annotation data not found at {SHARED_DATA} (../shared/data)")
    return SHARED_DATA

"""Shared fixtures: the real photos in ../shared/data and a small synthetic time-lapse."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("PTL_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real photos beside the checkout; skips (with the reason) where they are absent."""
    if not (SHARED_DATA / "README.md").exists():
        pytest.skip(f"real photo sets not found at {SHARED_DATA} "
                    "(set PTL_SHARED_DATA or check out shared/ beside the repo)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO

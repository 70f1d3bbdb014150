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


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory) -> Path:
    """A tiny synthetic pocket time-lapse (4 sessions of 320x240 photos, no night): read it, do not write to it."""
    from ptl_core import synthetic

    out = tmp_path_factory.mktemp("synth") / "photos"
    synthetic.generate(out, "demo", n_sessions=4, width=320, height=240, night_fraction=0.0, seed=3,
                       secondaries=(1, 2))
    return out


@pytest.fixture
def tiny_disk(tmp_path):
    """``make(size)`` mounts a tmpfs of ``size`` (e.g. ``"64k"``) in a fresh folder and returns that folder: a
    disk that fills up. Unmounted after the test; skips where mounting is not allowed (not root, no tmpfs)."""
    import subprocess

    mounted = []

    def make(size: str, name: str = "disk") -> Path:
        folder = tmp_path / name
        folder.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode})")
        mounted.append(folder)
        return folder

    yield make
    for folder in reversed(mounted):
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)

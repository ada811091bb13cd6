"""Shared fixtures. Real third-party data is read in place from ``$CROSSBFM_SHARED`` (default
``../shared``) and tests that need it skip with the reason when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

from crossbfm.paths import shared_dir


@pytest.fixture(scope="session")
def shared() -> Path:
    root = shared_dir()
    if not (root / "data").is_dir():
        pytest.skip(f"shared reference data not found at {root} (set CROSSBFM_SHARED)")
    return root


@pytest.fixture(scope="session")
def lafan_dir(shared: Path) -> Path:
    path = shared / "data" / "lafan1"
    if not any(path.glob("*.bvh")):
        pytest.skip(f"no LAFAN1 BVH clips in {path}")
    return path

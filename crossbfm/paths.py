"""Locations the toolkit reads from outside the workspace."""

from __future__ import annotations

import os
from pathlib import Path

SHARED_ENV = "CROSSBFM_SHARED"


def shared_dir() -> Path:
    """Folder with third-party reference data (``$CROSSBFM_SHARED``, default ``../shared``).

    Only tests and benchmarks read it; the embedded default pipeline never does.
    """
    return Path(os.environ.get(SHARED_ENV, "../shared")).resolve()

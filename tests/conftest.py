"""Shared fixtures. Real third-party data is read in place from ``$CROSSBFM_SHARED`` (default
``../shared``) and tests that need it skip with the reason when it is absent."""

from __future__ import annotations

import signal
import threading
import warnings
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


def _restore_default_sigint(when: str) -> None:
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        return
    handler = signal.getsignal(signal.SIGINT)
    if handler is not signal.default_int_handler:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        warnings.warn(f"SIGINT handler {handler!r} found {when}; restored", stacklevel=2)


@pytest.fixture(autouse=True)
def _default_sigint(request):
    """Every test runs with Python's own Ctrl-C handler, and whatever left another is named.

    Child processes inherit an ignored SIGINT, and Python then installs no KeyboardInterrupt
    handler: a test process left with ``SIG_IGN`` by something that ran in it before made the
    Ctrl-C tests' ``pipeline`` runs ignore Ctrl-C and finish with exit 0 in one CI run. A user's
    terminal starts the command with the default handler, which is what those tests check.
    """
    _restore_default_sigint(f"before {request.node.nodeid} (left by its fixtures or an earlier test)")
    yield
    _restore_default_sigint(f"after {request.node.nodeid}")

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


def pytest_configure() -> None:
    """The test process handles Ctrl-C as Python does by default, even where it was started with
    SIGINT ignored, so the processes the tests start inherit the default disposition.

    A shell without job control starts a background command (``.ci/run > log 2>&1 &`` in a script)
    with SIGINT and SIGQUIT ignored (POSIX), pytest-xdist's workers inherit that from the controller,
    and so do the ``pipeline`` runs the tests start: Python then installs no KeyboardInterrupt
    handler, and the Ctrl-C tests' runs ignored their SIGINT and finished with exit 0. A user's
    terminal starts the command with the default, which is what those tests check. Runs in the
    controller before it starts the workers, and in each worker.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _restore_default_sigint(when: str) -> None:
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        return
    handler = signal.getsignal(signal.SIGINT)
    if handler is not signal.default_int_handler:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        warnings.warn(f"SIGINT handler {handler!r} found {when}; restored", stacklevel=2)


@pytest.fixture(autouse=True)
def _default_sigint(request):
    """Guard: a test, fixture or library that leaves another SIGINT handler in the test process is
    named in a warning, and the next test gets Python's own again (the start-up case, an ignored
    SIGINT inherited from the shell, is :func:`pytest_configure`'s). Nothing in the suite sets one
    today; an in-process run (the inline executor, a Ray driver, a viewer) that did would make the
    Ctrl-C tests' ``pipeline`` runs inherit it.
    """
    _restore_default_sigint(f"before {request.node.nodeid} (left by its fixtures or an earlier test)")
    yield
    _restore_default_sigint(f"after {request.node.nodeid}")

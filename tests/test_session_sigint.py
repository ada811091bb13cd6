"""A test session started with SIGINT ignored still starts its processes with the default Ctrl-C
handling (tests/conftest.py's ``pytest_configure``): the Ctrl-C tests of tests/test_engine_reliability.py
and tests/test_ray_executor.py interrupt ``pipeline`` runs the session starts and expect exit 130."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from cli_procs import TESTS_DIR, cli_env

CHILD_SIGINT = "import signal; print(repr(signal.getsignal(signal.SIGINT)))"

SESSION_TEST = f"""
import subprocess, sys

def test_a_started_process_handles_ctrl_c():
    child = subprocess.run([sys.executable, "-c", {CHILD_SIGINT!r}], capture_output=True, text=True, check=True)
    assert child.stdout.strip() == "<built-in function default_int_handler>", child.stdout
"""


def _as_a_background_job(command: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``command`` run as ``command &`` in a script runs it: by a shell without job control, which
    starts it with SIGINT (and SIGQUIT) ignored."""
    return subprocess.run(
        ["sh", "-c", '"$@" & wait $!', "sh", *command],
        cwd=cwd,
        env={**cli_env(TESTS_DIR), "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"},  # a session of builtins and xdist only
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_a_background_job_starts_with_sigint_ignored():
    """What the session below is started with (how the CI run that failed both Ctrl-C tests was)."""
    child = _as_a_background_job([sys.executable, "-c", CHILD_SIGINT])
    assert child.stdout.strip() == "<Handlers.SIG_IGN: 1>", child


def test_a_session_started_as_a_background_job_gives_its_processes_the_default_ctrl_c(tmp_path):
    (tmp_path / "test_child.py").write_text(SESSION_TEST)
    # the CI's shape: the xdist controller, started so, starts the worker that runs the test
    pytest = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "xdist", "-n", "1", "test_child.py"]
    with_conftest = _as_a_background_job([*pytest, "-p", "conftest"], cwd=tmp_path)
    assert with_conftest.returncode == 0, with_conftest.stdout + with_conftest.stderr
    without = _as_a_background_job(pytest, cwd=tmp_path)  # the same session without the hook
    assert without.returncode == 1 and "<Handlers.SIG_IGN: 1>" in without.stdout, without.stdout + without.stderr

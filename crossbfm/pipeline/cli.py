"""The ``pipeline`` command (its commands: :mod:`crossbfm.pipeline.cli_commands`).

Exit codes:
    0  success
    1  a stage failed (its finished units are kept; the message lists each failed unit)
    2  bad configuration or usage (unknown stage or parameter, wrong type)
    3  the workspace is locked by another run (use --wait to queue behind it)
    4  verify found outputs that no longer match their manifests
    5  a requested stage is registered but not implemented yet
  130  interrupted (Ctrl-C); published units are kept

A plain ``run`` command line (:func:`crossbfm.pipeline.cli_run.plain_run_arguments`) runs without
importing typer, so a run with every stage cached costs little beyond interpreter start-up; every
other command line goes through the typer app, with its messages.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence
from typing import Any


def __getattr__(name: str) -> Any:
    if name == "app":  # the typer app, imported on first use
        from crossbfm.pipeline.cli_commands import app

        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main(args: Sequence[str] | None = None) -> None:
    """The ``pipeline`` console script: every outcome is one of the exit codes above."""
    from crossbfm.pipeline.cli_errors import run_cli, run_guarded
    from crossbfm.pipeline.cli_run import plain_run_arguments, run_stages

    warnings.showwarning = _show_warning  # stages warn in words (a robot left out), not source lines
    run_arguments = plain_run_arguments(sys.argv[1:] if args is None else args)
    if run_arguments is not None:
        sys.exit(run_guarded(lambda: run_stages(**run_arguments)))
    from crossbfm.pipeline.cli_commands import app

    sys.exit(run_cli(app, args))


if __name__ == "__main__":
    main()

"""How the ``pipeline`` command ends: one line on stderr and a documented exit code, never a traceback.

:func:`run_cli` calls the typer app outside its standalone mode and maps what comes back, and
:func:`run_guarded` maps the same way what a command run without typer raises (the plain ``run``
command lines of :mod:`crossbfm.pipeline.cli_run`):

* the toolkit's errors (:class:`~crossbfm.errors.CrossBFMError`): ``error: <message>``, the class's code;
* usage errors (unknown command or option, bad or missing value): one line naming the problem,
  with a did-you-mean or the valid choices, exit 2;
* Ctrl-C: ``interrupted; published units are kept``, exit 130;
* an operating-system error (permissions, a full disk): its message and path, exit 1;
* anything else is a bug: one line, with the traceback saved to a file the line names, exit 1.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from crossbfm.errors import CrossBFMError

USAGE_EXIT = 2
INTERRUPTED_EXIT = 130
INTERRUPTED_MESSAGE = "interrupted; published units are kept"


def click_exceptions() -> ModuleType:
    """The exception module of the click that typer raises from: typer >= 0.29 bundles its own
    copy (``typer._click``), older releases use the ``click`` distribution."""
    try:
        from typer._click import exceptions
    except ImportError:  # typer < 0.29
        from click import exceptions
    return exceptions


def _options(command: Any) -> list[str]:
    """The visible option names (``--jobs``, ``-j``) of a click command."""
    names: list[str] = []
    for param in getattr(command, "params", []):
        if getattr(param, "param_type_name", "") == "option" and not getattr(param, "hidden", False):
            names.extend(param.opts)
    return names


def _subcommands(ctx: Any) -> dict[str, Any]:
    group = ctx.command
    if not hasattr(group, "list_commands"):
        return {}
    return {name: group.get_command(ctx, name) for name in group.list_commands(ctx)}


def _root_context(ctx: Any) -> Any:
    while ctx.parent is not None:
        ctx = ctx.parent
    return ctx


def usage_message(exc: Exception, exceptions: ModuleType) -> str:
    """One line naming what was wrong with the command line, with a did-you-mean where it applies."""
    import difflib

    ctx = getattr(exc, "ctx", None)
    where = f"'{ctx.command_path}'" if ctx is not None else "the command"
    message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
    if ctx is not None and (isinstance(exc, exceptions.NoArgsIsHelpError) or message == "Missing command."):
        commands = ", ".join(_subcommands(ctx))
        return f"missing command for {where}; commands: {commands} (see '{ctx.command_path} --help')"
    if isinstance(exc, exceptions.NoSuchOption) and ctx is not None:
        option = exc.option_name
        if hasattr(ctx.command, "list_commands"):  # an option given before the command name
            owners = [name for name, cmd in _subcommands(ctx).items() if option in _options(cmd)]
            if owners:
                example = "run" if "run" in owners else owners[0]
                return (
                    f"{option} belongs after the command name, not before it: "
                    f"'{ctx.command_path} {example} {option} ...'"
                )
        valid = sorted(set(_options(ctx.command)))
        close = difflib.get_close_matches(option, valid, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]}?" if close else ""
        choices = f"its options: {', '.join(valid)}" if valid else "it takes no options"
        return f"{where} has no option {option}{hint} ({choices})"
    if isinstance(exc, exceptions.UsageError) and ctx is not None and "No such command" in message:
        if "Did you mean" not in message:
            message += f" (commands: {', '.join(_subcommands(ctx))})"
    message = " ".join(message.split())
    if ctx is not None:
        message += f" (see '{ctx.command_path} --help')"
    return message


def _save_traceback(exc: BaseException) -> str:
    import tempfile  # here, as difflib above: a command that ends well imports neither
    import traceback

    with tempfile.NamedTemporaryFile("w", prefix="crossbfm-crash-", suffix=".txt", delete=False) as f:
        f.write("".join(traceback.format_exception(exc)))
        return f.name


def run_cli(app: Any, args: Sequence[str] | None = None, prog_name: str = "pipeline") -> int:
    """Run the typer ``app`` and return the exit code, having printed at most one error line to stderr."""
    import typer

    exceptions = click_exceptions()

    def call() -> Any:
        try:
            return app(args=None if args is None else list(args), prog_name=prog_name, standalone_mode=False)
        except typer.Abort:  # an interrupted prompt
            return INTERRUPTED_EXIT
        except typer.Exit as exc:
            return exc.exit_code
        except exceptions.UsageError as exc:
            print(f"error: {usage_message(exc, exceptions)}", file=sys.stderr)
            return USAGE_EXIT
        except exceptions.ClickException as exc:
            print(f"error: {exc.format_message()}", file=sys.stderr)
            return exc.exit_code

    return run_guarded(call)


def run_guarded(call: Callable[[], Any]) -> int:
    """Call ``call`` (a command) and return its exit code, having printed at most one error line to
    stderr: the toolkit's errors with their codes, Ctrl-C, operating-system errors and bugs."""
    try:
        code = call()
    except CrossBFMError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        code = INTERRUPTED_EXIT
    except BrokenPipeError:  # `pipeline show x | head`
        return 0
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        print(f"error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: keep the traceback, but in a file
        path = _save_traceback(exc)
        print(f"error: unexpected {type(exc).__name__}: {exc} (a bug; traceback saved to {path})", file=sys.stderr)
        return 1
    # typer turns Ctrl-C into Exit(130); outside standalone mode that comes back as the return value
    if code == INTERRUPTED_EXIT:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return INTERRUPTED_EXIT
    return code if isinstance(code, int) else 0

"""The ``pipeline run`` command's body, and its plain command lines read without typer.

A no-op ``run`` (every stage cached) is meant to cost little beyond interpreter start-up, and
typer is most of what it would cost: importing it, building the click command of every
``pipeline`` command, and coercing each option's value through a pydantic ``TypeAdapter`` (which
imports pydantic). :func:`plain_run_arguments` reads the command lines that need none of that:
``run`` followed only by the options of :data:`RUN_OPTIONS` in their plain forms (``--name value``,
``--name=value``, ``-x value``, flags alone), each value well formed and each single-valued
option given once. It returns exactly the arguments typer would pass to the command (a test
checks both the table against typer's declaration of ``run`` and the results against typer's);
any other command line (``--help``, a bad value, a typo, a value starting with ``-``) gives
``None``, and typer parses it, with its messages.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crossbfm.pipeline.store import DEFAULT_WORKSPACE


@dataclass(frozen=True)
class RunOption:
    """One option of ``run`` as typer declares it: its parameter name, its spellings, the type its
    values convert to (``bool`` for a flag), whether it repeats, and its default."""

    name: str
    flags: tuple[str, ...]
    kind: type
    repeated: bool = False
    default: Any = None
    negation: str | None = None  # the flag that sets a bool option back to False


RUN_OPTIONS = (
    RunOption("until", ("--until",), str),
    RunOption("from_", ("--from",), str),
    RunOption("only", ("--only",), str),
    RunOption("force", ("--force",), str, repeated=True),
    RunOption("jobs", ("--jobs", "-j"), int),
    RunOption("wait", ("--wait",), bool, default=False, negation="--no-wait"),
    RunOption("executor", ("--executor",), str),
    RunOption("ray_address", ("--ray-address",), str),
    RunOption("nproc", ("--nproc",), int),
    RunOption("workspace", ("--workspace", "-w"), Path, default=DEFAULT_WORKSPACE),
    RunOption("config", ("--config", "-c"), Path),
    RunOption("set_", ("--set", "-s"), str, repeated=True),
    RunOption("graph", ("--graph",), str),
    RunOption("quiet", ("--quiet", "-q"), bool, default=False),
)
"""``run``'s options; both ``int`` options take values >= 1."""

_SPELLINGS = {flag: option for option in RUN_OPTIONS for flag in (*option.flags, option.negation) if flag}
_POSITIVE_INT = re.compile(r"[1-9][0-9]*")


def _plain_value(option: RunOption, text: str) -> Any | None:
    """``text`` converted as typer would, or ``None`` where typer might read it otherwise (or refuse it)."""
    if not text or text.startswith("-") or not text.isprintable():
        return None
    if option.kind is int:
        return int(text) if _POSITIVE_INT.fullmatch(text) else None
    return option.kind(text)


def plain_run_arguments(argv: Sequence[str]) -> dict[str, Any] | None:
    """The keyword arguments of :func:`run_stages` for ``argv`` (the words after ``pipeline``) when
    it is a plain ``run`` command line; ``None`` for anything typer has to read."""
    if not argv or argv[0] != "run":
        return None
    values: dict[str, Any] = {}
    words = iter(argv[1:])
    for word in words:
        flag, equals, inline = word.partition("=") if word.startswith("--") else (word, "", "")
        option = _SPELLINGS.get(flag)
        if option is None:
            return None
        if option.kind is bool:
            if equals or option.name in values:
                return None
            values[option.name] = flag != option.negation
            continue
        value = _plain_value(option, inline if equals else next(words, ""))
        if value is None:
            return None
        if option.repeated:
            values.setdefault(option.name, []).append(value)
        elif option.name in values:
            return None
        else:
            values[option.name] = value
    return {option.name: values.get(option.name, option.default) for option in RUN_OPTIONS}


def run_stages(
    until: str | None,
    from_: str | None,
    only: str | None,
    force: list[str] | None,
    jobs: int | None,
    wait: bool,
    executor: str | None,
    ray_address: str | None,
    nproc: int | None,
    workspace: Path,
    config: Path | None,
    set_: list[str] | None,
    graph: str | None,
    quiet: bool,
) -> None:
    """``pipeline run``: bring stages up to date, skipping every unit whose content key is stored."""
    from crossbfm.pipeline.cli_options import open_from_options, processes_overrides
    from crossbfm.pipeline.reporting import RichReporter, summarize_metrics

    processes = {} if nproc is None else processes_overrides(graph, nproc)
    pipeline = open_from_options(workspace, config, set_, graph, command_overrides=processes)
    report = pipeline.run(
        until=until,
        from_=from_,
        only=only,
        force=tuple(force or ()),
        jobs=jobs,
        wait=wait,
        reporter=RichReporter(quiet),
        executor=executor,
        ray_address=ray_address,
    )
    built = [(name, info["metrics"]) for name, info in report.stages.items() if info["status"] == "built"]
    if built and not quiet:  # a run with every stage cached does not import rich
        from rich.console import Console

        console = Console()
        for name, metrics in built:
            if metrics:
                console.print(f"{name}: {summarize_metrics(metrics, limit=None)}")

"""Options every ``pipeline`` command that opens a workspace shares, and opening it from them.

The option types (``Workspace``, ``ConfigFile``, ...) are built on first use: opening a workspace
(a plain ``run`` command line, :mod:`crossbfm.pipeline.cli_run`) does not import typer.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

from crossbfm.pipeline.config import parse_override

OPTION_TYPES = ("Workspace", "ConfigFile", "Sets", "Graph", "Quiet", "Last")


def _option_types() -> dict[str, Any]:
    import typer

    return {
        "Workspace": Annotated[Path, typer.Option("--workspace", "-w", help="Workspace folder holding the store.")],
        "ConfigFile": Annotated[
            Path | None,
            typer.Option("--config", "-c", help="TOML configuration (default: <workspace>/pipeline.toml)."),
        ],
        "Sets": Annotated[
            list[str] | None,
            typer.Option("--set", "-s", help="Override a parameter: stage.param=value (repeatable)."),
        ],
        "Graph": Annotated[
            str | None, typer.Option("--graph", help="Extension stage graph, module:ATTR.", hidden=True)
        ],
        "Quiet": Annotated[bool, typer.Option("--quiet", "-q", help="Only errors.")],
        "Last": Annotated[
            bool,
            typer.Option(
                "--last", help="Use the configuration the last run in this workspace resolved (with its --set)."
            ),
        ],
    }


def __getattr__(name: str) -> Any:
    if name not in OPTION_TYPES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals().update(_option_types())
    return globals()[name]


def open_from_options(
    workspace: Path,
    config: Path | None,
    sets: list[str] | None,
    graph: Any = None,
    command_overrides: Mapping[str, Any] | None = None,
    last: bool = False,
):
    """The :class:`~crossbfm.pipeline.engine.Pipeline` the command-line options describe.

    ``command_overrides`` are a command's own options as ``{"stage.param": value}`` (the sweep's
    ``--robot``); they apply after ``--set``. ``last`` takes every parameter from the workspace's
    record of its last run instead of the configuration file and ``--set``.
    """
    from crossbfm.pipeline.api import open_pipeline

    if last:
        return _open_last(workspace, config, sets, graph)
    overrides: dict[str, Any] = {}
    for text in sets or []:
        stage, param, value = parse_override(text)
        overrides[f"{stage}.{param}"] = value
    overrides.update(command_overrides or {})
    return open_pipeline(workspace, config, overrides, graph)


def _open_last(workspace: Path, config: Path | None, sets: list[str] | None, graph: Any):
    from crossbfm.errors import ConfigError
    from crossbfm.pipeline.api import open_pipeline
    from crossbfm.pipeline.store import Store

    if config is not None or sets:
        raise ConfigError("--last takes the whole configuration from the last run; drop --config and --set")
    params = Store(Path(workspace).resolve()).read_last_run()
    if params is None:
        raise ConfigError(
            f"--last: no run recorded in workspace {workspace} (its last_run.json is absent or unreadable)"
        )
    pipeline = open_pipeline(workspace, None, {}, graph)
    overrides = {f"{stage}.{name}": value for stage, values in params.items() for name, value in values.items()}
    unknown = sorted({key.partition(".")[0] for key in overrides} - set(pipeline.graph.names))
    if unknown:
        raise ConfigError(f"--last: the last run had stages {unknown} that this graph lacks (another --graph?)")
    return open_pipeline(workspace, None, overrides, graph)


def processes_overrides(graph: Any, processes: int) -> dict[str, Any]:
    """``{"stage.processes": processes}`` for each stage of the graph (``--graph``, else the default)
    whose parameters have ``processes``: the stages that train data-parallel (``run --nproc``)."""
    import dataclasses

    from crossbfm.pipeline.api import load_graph
    from crossbfm.pipeline.registry import default_graph

    stages = (load_graph(graph) or default_graph()).stages
    return {
        f"{stage.name}.processes": processes
        for stage in stages
        if "processes" in {f.name for f in dataclasses.fields(stage.Params)}
    }

"""Options every ``pipeline`` command that opens a workspace shares, and opening it from them."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import typer

from crossbfm.pipeline.config import parse_override

Workspace = Annotated[Path, typer.Option("--workspace", "-w", help="Workspace folder holding the store.")]
ConfigFile = Annotated[Path | None, typer.Option("--config", "-c", help="TOML configuration (default: <workspace>/pipeline.toml).")]
Sets = Annotated[list[str] | None, typer.Option("--set", "-s", help="Override a parameter: stage.param=value (repeatable).")]
Graph = Annotated[str | None, typer.Option("--graph", help="Extension stage graph, module:ATTR.", hidden=True)]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Only errors.")]


def open_from_options(
    workspace: Path,
    config: Path | None,
    sets: list[str] | None,
    graph: Any = None,
    command_overrides: Mapping[str, Any] | None = None,
):
    """The :class:`~crossbfm.pipeline.engine.Pipeline` the command-line options describe.

    ``command_overrides`` are a command's own options as ``{"stage.param": value}`` (the sweep's
    ``--robot``); they apply after ``--set``.
    """
    from crossbfm.pipeline.api import open_pipeline

    overrides: dict[str, Any] = {}
    for text in sets or []:
        stage, param, value = parse_override(text)
        overrides[f"{stage}.{param}"] = value
    overrides.update(command_overrides or {})
    return open_pipeline(workspace, config, overrides, graph)

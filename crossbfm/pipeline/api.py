"""The pipeline operations as plain functions (``crossbfm.pipeline.run(until="encoder")``).

Each function builds a :class:`~crossbfm.pipeline.engine.Pipeline` from the same arguments the
CLI takes, so Python and shell use behave identically.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from crossbfm.errors import ConfigError
from crossbfm.pipeline.engine import Pipeline, RunReport, StageState
from crossbfm.pipeline.registry import StageGraph
from crossbfm.pipeline.reporting import Reporter
from crossbfm.pipeline.store import DEFAULT_WORKSPACE


def load_graph(spec: str | None) -> StageGraph | None:
    """``"package.module:ATTR"`` naming a sequence of stage classes (an extension graph), or None."""
    if spec is None:
        return None
    module, _, attr = spec.partition(":")
    try:
        stages = getattr(importlib.import_module(module), attr or "STAGES")
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"--graph {spec!r}: {exc}") from None
    return StageGraph(stages)


def open_pipeline(
    workspace: Path | str = DEFAULT_WORKSPACE,
    config: Path | str | None = None,
    overrides: Mapping[str, Any] | None = None,
    graph: str | StageGraph | None = None,
) -> Pipeline:
    if isinstance(graph, str):
        graph = load_graph(graph)
    return Pipeline(workspace=workspace, config_file=config, overrides=overrides, graph=graph)


def run(
    until: str | None = None,
    *,
    from_: str | None = None,
    only: str | None = None,
    force: tuple[str, ...] = (),
    jobs: int | None = None,
    wait: bool = False,
    workspace: Path | str = DEFAULT_WORKSPACE,
    config: Path | str | None = None,
    overrides: Mapping[str, Any] | None = None,
    graph: str | StageGraph | None = None,
    reporter: Reporter | None = None,
    executor: str | None = None,
    ray_address: str | None = None,
) -> RunReport:
    """Bring the stages up to ``until`` (default: the last implemented stage) up to date."""
    pipeline = open_pipeline(workspace, config, overrides, graph)
    return pipeline.run(
        until=until,
        from_=from_,
        only=only,
        force=force,
        jobs=jobs,
        wait=wait,
        reporter=reporter,
        executor=executor,
        ray_address=ray_address,
    )


def status(workspace: Path | str = DEFAULT_WORKSPACE, config=None, overrides=None, graph=None) -> list[StageState]:
    return open_pipeline(workspace, config, overrides, graph).status()


def show(stage: str, workspace: Path | str = DEFAULT_WORKSPACE, config=None, overrides=None, graph=None) -> dict[str, Any]:
    return open_pipeline(workspace, config, overrides, graph).show(stage)


def verify(workspace: Path | str = DEFAULT_WORKSPACE, graph=None) -> dict[str, dict[str, list[str]]]:
    return open_pipeline(workspace, graph=graph).verify()


def gc(workspace: Path | str = DEFAULT_WORKSPACE, config=None, overrides=None, graph=None, dry_run: bool = False) -> list[Path]:
    return open_pipeline(workspace, config, overrides, graph).gc(dry_run=dry_run)

"""The ``pipeline`` commands, as a typer app (:mod:`crossbfm.pipeline.cli` is the entry point).

Importing this module imports typer and every feature package's commands; a plain ``run`` command
line does neither (:mod:`crossbfm.pipeline.cli_run`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from crossbfm.errors import IntegrityError
from crossbfm.pipeline.cli_options import (
    ConfigFile,
    Graph,
    Last,
    Quiet,
    Sets,
    Workspace,
    open_from_options,
)
from crossbfm.pipeline.cli_run import run_stages
from crossbfm.pipeline.config import params_to_toml
from crossbfm.pipeline.store import DEFAULT_WORKSPACE

app = typer.Typer(
    add_completion=False,
    help="CrossBFM pipeline: ingest -> retarget -> align -> label -> encoder -> flow -> tracker -> evaluate.",
    epilog="Exit codes: 0 ok, 1 stage failed, 2 bad configuration, 3 workspace locked, "
    "4 verify found corruption, 5 stage not implemented, 130 interrupted.",
)


def _console(quiet: bool = False):
    from rich.console import Console

    return Console(quiet=quiet)


@app.command()
def run(
    until: Annotated[
        str | None, typer.Option(help="Last stage to bring up to date (default: last implemented).")
    ] = None,
    from_: Annotated[str | None, typer.Option("--from", help="Re-run this stage and everything after it.")] = None,
    only: Annotated[str | None, typer.Option(help="Run only this stage; its inputs must be up to date.")] = None,
    force: Annotated[list[str] | None, typer.Option(help="Rebuild this stage even if fresh (repeatable).")] = None,
    jobs: Annotated[
        int | None, typer.Option("--jobs", "-j", min=1, help="Parallel units, >= 1 (default: number of cores).")
    ] = None,
    wait: Annotated[bool, typer.Option(help="Wait for the workspace lock instead of exiting.")] = False,
    executor: Annotated[
        str | None,
        typer.Option(help="Where units run: local (process pool) or ray (default: pipeline.toml's, else local)."),
    ] = None,
    ray_address: Annotated[
        str | None, typer.Option(help="host:port of a running Ray cluster (default: start one on this machine).")
    ] = None,
    nproc: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Data-parallel processes per training unit (encoder, flow), launched with torchrun; "
            "sets STAGE.processes for each stage that has it (batch sizes are per process).",
        ),
    ] = None,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    graph: Graph = None,
    quiet: Quiet = False,
) -> None:
    """Bring stages up to date, skipping everything whose content key is already in the store."""
    run_stages(**locals())


@app.command()
def status(
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    graph: Graph = None,
    last: Last = False,
) -> None:
    """Each stage fresh, stale (and why), missing, corrupt or not implemented."""
    table = _table("stage", "status", "key", "why")
    colours = {"fresh": "green", "stale": "yellow", "missing": "yellow", "corrupt": "red"}
    for state in open_from_options(workspace, config, set_, graph, last=last).status():
        colour = colours.get(state.status, "dim")
        table.add_row(state.stage, f"[{colour}]{state.status}[/{colour}]", state.key[:12], "; ".join(state.reasons))
    _console().print(table)


@app.command()
def show(
    stage: str,
    as_json: Annotated[bool, typer.Option("--json", help="Print the full manifest as JSON.")] = False,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    graph: Graph = None,
    last: Last = False,
) -> None:
    """A stage's manifest: parameters, outputs, metrics, units and lineage."""
    info = open_from_options(workspace, config, set_, graph, last=last).show(stage)
    if as_json:
        print(json.dumps(info, indent=1, sort_keys=True))
        return
    console = _console()
    console.print(f"[bold]{stage}[/bold]  {info.get('status')}  key {info['key']}")
    if "units" not in info:
        console.print("; ".join(info.get("reasons", [])))
        return
    console.print(f"params: {json.dumps(info['params'], sort_keys=True)}")
    lineage = ", ".join(f"{d} {k['key'][:12]}" for d, k in info["lineage"].items())
    console.print(f"lineage: {lineage or '(a source stage: no inputs)'}")
    if info["metrics"]:
        table = _table("metric", "value")
        for k, v in info["metrics"].items():
            table.add_row(k, json.dumps(v) if not isinstance(v, str) else v)
        console.print(table)
    units = _table("unit", "files", "bytes", "metrics")
    for unit in info["units"]:
        size = sum(o["bytes"] for o in unit["outputs"])
        scalars = {k: v for k, v in unit["metrics"].items() if isinstance(v, int | float)}
        units.add_row(unit["name"], str(len(unit["outputs"])), f"{size:,}", json.dumps(scalars))
    console.print(units)


def _table(*columns: str):
    """A rich table that wraps long values instead of cutting them with an ellipsis."""
    from rich.table import Table

    table = Table(*columns)
    for column in table.columns:
        column.overflow = "fold"
    return table


@app.command()
def verify(
    manifest: Annotated[
        Path | None,
        typer.Argument(help="A release manifest (OUT/manifests/NAME.json): check that release instead of the store."),
    ] = None,
    release_dir: Annotated[
        Path | None, typer.Option("--dir", help="The release folder the manifest describes (default: OUT/NAME).")
    ] = None,
    workspace: Workspace = DEFAULT_WORKSPACE,
    graph: Graph = None,
) -> None:
    """Re-hash every stored output (or a release, given its manifest) against its manifest; exit 4 naming each damaged file."""
    if manifest is not None:
        from crossbfm.release.cli import verify_release_command

        verify_release_command(manifest, release_dir)
        return
    problems = open_from_options(workspace, None, None, graph).verify()
    if not problems:
        _console().print("all outputs match their manifests")
        return
    lines = [f"{folder}/{path}" for damaged in problems.values() for folder, paths in damaged.items() for path in paths]
    raise IntegrityError("outputs that no longer match their manifests:\n  " + "\n  ".join(lines))


@app.command()
def gc(
    dry_run: Annotated[bool, typer.Option(help="List what would be removed.")] = False,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    graph: Graph = None,
) -> None:
    """Drop store entries and units the current configuration does not reference."""
    removed = open_from_options(workspace, config, set_, graph).gc(dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    _console().print(f"{verb} {len(removed)} store folders")
    for path in removed:
        _console().print(f"  {path}")


@app.command()
def stages(graph: Graph = None) -> None:
    """The stage graph in order, with inputs and whether each is implemented."""
    from crossbfm.pipeline.api import load_graph
    from crossbfm.pipeline.registry import default_graph

    for stage in (load_graph(graph) or default_graph()).stages:
        flag = "" if stage.implemented else "  (not implemented yet)"
        inputs = ", ".join(stage.inputs) or "-"
        print(f"{stage.name:<9} <- {inputs:<24} {stage.description}{flag}")


@app.command()
def config(
    workspace: Workspace = DEFAULT_WORKSPACE, config: ConfigFile = None, set_: Sets = None, graph: Graph = None
) -> None:
    """Print the resolved configuration as TOML (defaults + file + --set)."""
    print(params_to_toml(open_from_options(workspace, config, set_, graph).params))


def _register_feature_commands() -> None:
    """Feature packages add their commands (robots, view, release, sweep, report, generate) through a register(app) hook."""
    from crossbfm.evaluate.cli import register as register_report
    from crossbfm.flow.cli import register as register_generate
    from crossbfm.release.cli import register as register_release
    from crossbfm.robots.cli import register as register_robots
    from crossbfm.sweeps.cli import register as register_sweeps
    from crossbfm.viewer.cli import register as register_viewer

    for register in (
        register_robots,
        register_viewer,
        register_release,
        register_sweeps,
        register_report,
        register_generate,
    ):
        register(app)


_register_feature_commands()

"""``pipeline sweep ...`` commands (added to the ``pipeline`` app by :func:`register`).

``pipeline sweep corruption [--robot R] [--regime deploy|train] [--grid KIND=V1,V2 ...] [-w WS] [--set ...]``
brings ingest .. encoder up to date (cached stages are skipped) and then the sweep stage, in the
graph :data:`crossbfm.sweeps.graph.SWEEP_STAGES` (or ``SWEEP_TRACKING_STAGES``, below). ``--grid`` gives the whole grid: the kinds it
names get those magnitudes and the kinds it does not name are left out (without ``--grid`` the
configured or default grid is used). Kinds: ``bias`` (multiples of 0.027 rad rms), ``noise``
(sigma, rad), ``shift`` (delta, frames), ``clip_offset`` (k, frames). Where the workspace's
tracker stage is up to date for the configuration (and without ``--no-tracking``), the sweep runs in
the tracking graph and fills the closed-loop tracking columns in the deployment regime; it never
trains a tracker itself.
"""

from __future__ import annotations

from typing import Annotated, Any

import typer

from crossbfm.errors import ConfigError
from crossbfm.pipeline.cli_options import ConfigFile, Quiet, Sets, Workspace, open_from_options
from crossbfm.pipeline.store import DEFAULT_WORKSPACE

GRID_FIELDS = {"bias": "bias", "noise": "noise_rad", "shift": "shift_frames", "clip_offset": "clip_offset_frames"}


def grid_overrides(grid: list[str]) -> dict[str, Any]:
    """``["bias=1,2", "shift=-2,2"]`` -> sweep overrides setting every grid field (unnamed kinds empty)."""
    values: dict[str, Any] = {f"sweep.{field}": () for field in GRID_FIELDS.values()}
    for text in grid:
        kind, sep, magnitudes = text.partition("=")
        kind = kind.strip()
        if not sep or kind not in GRID_FIELDS:
            raise ConfigError(f"--grid expects KIND=V1,V2,... with KIND one of {', '.join(GRID_FIELDS)}; got {text!r}")
        values[f"sweep.{GRID_FIELDS[kind]}"] = tuple(v.strip() for v in magnitudes.split(",") if v.strip())
    return {k: tuple(_number(v, k) for v in vs) for k, vs in values.items()}


def _number(text: str, where: str) -> float | int:
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"--grid {where}: {text!r} is not a number") from None


def corruption(
    robot: Annotated[
        str | None, typer.Option(help="Robot whose encoder input is corrupted (default: first robot).")
    ] = None,
    regime: Annotated[
        str | None, typer.Option(help="deploy: feed the trained encoder; train: retrain per point.")
    ] = None,
    grid: Annotated[
        list[str] | None, typer.Option(help="KIND=V1,V2 (repeatable; bias, noise, shift, clip_offset).")
    ] = None,
    tracking: Annotated[
        bool, typer.Option(help="Fill the tracking columns where the workspace's trackers are up to date.")
    ] = True,
    jobs: Annotated[int | None, typer.Option("--jobs", "-j", help="Parallel units (default: number of cores).")] = None,
    wait: Annotated[bool, typer.Option(help="Wait for the workspace lock instead of exiting.")] = False,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    quiet: Quiet = False,
    graph: Annotated[
        str | None, typer.Option("--graph", help="Stage graph, module:ATTR (default: the sweep graphs).", hidden=True)
    ] = None,
) -> None:
    """Retarget-corruption ablation: one robot's encoder input corrupted; alignment, phase and tracking per grid point."""
    from rich.console import Console

    from crossbfm.pipeline.reporting import RichReporter
    from crossbfm.sweeps.graph import corruption_pipeline

    overrides: dict[str, Any] = {}
    if robot is not None:
        overrides["sweep.robot"] = robot
    if regime is not None:
        overrides["sweep.regime"] = regime
    if grid:
        overrides.update(grid_overrides(grid))

    def open_graph(chosen: Any) -> Any:
        return open_from_options(workspace, config, set_, chosen, command_overrides=overrides)

    pipeline = open_graph(graph) if graph is not None else corruption_pipeline(open_graph, tracking)
    pipeline.run(until="sweep", jobs=jobs, wait=wait, reporter=RichReporter(quiet))
    entry = pipeline.entry("sweep")
    console = Console(quiet=quiet)
    console.print(entry.file("corruption.md").read_text(), markup=False, highlight=False)
    for name in ("corruption.csv", "corruption_clips.csv", "corruption.png"):
        console.print(f"{name}: {entry.file(name)}", markup=False, highlight=False)


def register(app: typer.Typer) -> None:
    """Add the ``sweep`` command group to the ``pipeline`` app."""
    sweep_app = typer.Typer(no_args_is_help=True, help="Ablation sweeps over the encoder's input.")
    sweep_app.command("corruption")(corruption)
    app.add_typer(sweep_app, name="sweep")

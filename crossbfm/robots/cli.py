"""``pipeline robots`` (list every robot config found) and ``pipeline robots check FILE``."""

from __future__ import annotations

import math
from typing import Annotated

import typer

from crossbfm.errors import CrossBFMError

CHECK_FAILED_EXIT = 2
"""A config whose slots disagree with G1's conventions is bad configuration (exit 2)."""

robots_app = typer.Typer(
    invoke_without_command=True,
    help="Robot configs: list them (shipped and on $CROSSBFM_ROBOT_CONFIGS), or check one against G1.",
)


def _console():
    from rich.console import Console

    return Console()


@robots_app.callback()
def robots(ctx: typer.Context) -> None:
    """Every robot config found by name: where its model resolves from, joints, filled slots, key bodies."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.table import Table

    from crossbfm.robots.config import CONFIG_DIR, load_robot, robot_config_files
    from crossbfm.robots.resolve import resolve_model

    table = Table("robot", "joints", "slots", "key bodies", "model (Menagerie folder/file)", "config")
    for name, path in robot_config_files().items():
        config = load_robot(path)
        try:
            model_path = resolve_model(config)
            model = f"{model_path.parent.name}/{model_path.name}"
        except CrossBFMError:
            model = "[red]not found[/red] (add its folder to $CROSSBFM_ROBOT_PATH)"
        key_bodies = sum(point is not None for point in config.key_bodies)
        where = "shipped" if path.parent == CONFIG_DIR else str(path)
        table.add_row(
            name, str(len(config.joint_slots)), f"{len({j.slot for j in config.joint_slots})}/33", f"{key_bodies}/8", model, where
        )
    _console().print(table)


@robots_app.command("check")
def check(
    file: Annotated[str, typer.Argument(help="A robot config: its .toml path or a registry name.")],
) -> None:
    """Compile the config and compare every slot's signs and offsets with G1's by posing both robots.

    Prints one row per slot and the [joints] line that fixes each failure; exit 2 on a failure.
    """
    from rich.table import Table

    from crossbfm.robots.check import TOLERANCE_RAD, check_robot

    result = check_robot(file)
    console = _console()
    console.print(f"robot {result.robot} ({result.source}): compiles; {result.bodies} bodies, {result.joints} joints")
    table = Table("slot", "joint", "status", "error [rad]", "where / note", "fix")
    colour = {"ok": "green", "fail": "red", "approximate": "yellow", "not checked": "dim"}
    for slot in result.slots:
        error = "-" if math.isnan(slot.error_rad) else f"{slot.error_rad:.3f}"
        status = f"[{colour[slot.status]}]{slot.status}[/{colour[slot.status]}]"
        table.add_row(slot.slot, slot.joint, status, error, slot.note, slot.fix or "")
    console.print(table)
    for warning in result.warnings:
        console.print(f"warning: {warning}")
    if result.failures:
        console.print(f"{len(result.failures)} slot(s) differ from G1's conventions by more than {TOLERANCE_RAD} rad; fixes:")
        for slot in result.failures:
            console.print(f"  {slot.fix}" if slot.fix else f"  {slot.slot}: no single change found ({slot.note})")
        raise typer.Exit(CHECK_FAILED_EXIT)
    console.print("every checked slot follows G1's conventions")


def register(app: typer.Typer) -> None:
    app.add_typer(robots_app, name="robots")


__all__ = ["register", "robots_app"]

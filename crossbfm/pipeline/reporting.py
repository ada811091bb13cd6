"""How a run tells the user what it is doing: silent (Python API) or rich progress bars (CLI)."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from functools import cached_property
from typing import Any, Protocol


class Reporter(Protocol):
    def stage_cached(self, stage: str, key: str) -> None: ...
    def stage_started(self, stage: str, total: int, reused: int) -> None: ...
    def unit_finished(self, stage: str, unit: str, ok: bool) -> None: ...
    def stage_units_done(self, stage: str) -> None: ...
    def stage_built(self, stage: str, key: str, built: int, reused: int, metrics: Mapping[str, Any]) -> None: ...
    def note(self, message: str) -> None: ...


class SilentReporter:
    def stage_cached(self, stage: str, key: str) -> None:
        pass

    def stage_started(self, stage: str, total: int, reused: int) -> None:
        pass

    def unit_finished(self, stage: str, unit: str, ok: bool) -> None:
        pass

    def stage_units_done(self, stage: str) -> None:
        pass

    def stage_built(self, stage: str, key: str, built: int, reused: int, metrics: Mapping[str, Any]) -> None:
        pass

    def note(self, message: str) -> None:
        pass


def flatten_scalars(metrics: Mapping[str, Any], prefix: str = "") -> list[tuple[str, int | float]]:
    """``[("alignment.g1", 0.55), ...]``: the numbers in nested metric tables, dotted names."""
    items: list[tuple[str, int | float]] = []
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            items.extend(flatten_scalars(value, f"{prefix}{key}."))
        elif isinstance(value, int | float) and not isinstance(value, bool):
            items.append((f"{prefix}{key}", value))
    return items


def summarize_metrics(metrics: Mapping[str, Any], limit: int | None = 8, stage: str = "") -> str:
    """A stage's numeric metrics, ``name=value`` separated by spaces (the first ``limit``, or all;
    a cut list says how many are left and where to see them)."""
    items = flatten_scalars(metrics)
    shown = items if limit is None else items[:limit]
    text = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in shown)
    if len(shown) < len(items):
        text += f" (+{len(items) - len(shown)} more: pipeline show {stage or 'STAGE'})"
    return text


class RichReporter:
    """One progress bar per stage that runs units; one line per cached or finished stage."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self._progress = None
        self._task = None

    @cached_property
    def console(self):
        """rich's console, made on first use: a run with every stage cached prints plain lines and
        does not pay for importing rich."""
        from rich.console import Console

        return Console(stderr=True, quiet=self.quiet)

    def stage_cached(self, stage: str, key: str) -> None:
        if not self.quiet:
            print(f"{stage:<9} cached  {key[:12]}", file=sys.stderr, flush=True)

    def stage_started(self, stage: str, total: int, reused: int) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(
            TextColumn(f"{stage:<9}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.description}"),
            console=self.console,
            transient=True,
        )
        self._progress.start()
        suffix = f"({reused} reused)" if reused else ""
        self._task = self._progress.add_task(suffix, total=total)

    def unit_finished(self, stage: str, unit: str, ok: bool) -> None:
        if not ok:
            self.console.print(f"[red]{stage:<9} failed  {unit}[/red]")
        self._progress.update(self._task, advance=1, description=unit)

    def stage_units_done(self, stage: str) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def stage_built(self, stage: str, key: str, built: int, reused: int, metrics: Mapping[str, Any]) -> None:
        summary = summarize_metrics(metrics, stage=stage)
        self.console.print(
            f"[green]{stage:<9}[/green] built   {key[:12]}  units {built} built / {reused} reused  {summary}"
        )

    def note(self, message: str) -> None:
        self.console.print(f"[yellow]{message}[/yellow]")

"""Source stage: one unit per item, each writing ``values.npy``."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from crossbfm.errors import InputError
from crossbfm.pipeline.stage import Params, Stage, UnitSpec


@dataclass(frozen=True, kw_only=True)
class SourceParams(Params):
    n_items: int = 4
    length: int = 1000
    sleep_s: float = 0.0
    item_offsets: tuple[str, ...] = ()
    """Per-item offsets as ``name=value`` (``item2=5``); only the named units change."""
    failing_items: tuple[str, ...] = ()
    """Items whose unit raises an InputError, as a stage does on bad input."""


def _offsets(params: SourceParams) -> dict[str, float]:
    return {k: float(v) for k, _, v in (item.partition("=") for item in params.item_offsets)}


class SourceStage(Stage):
    name = "source"
    Params = SourceParams
    description = "toy source"
    unit_scoped_params = ("n_items", "item_offsets", "failing_items")

    def units(self, ctx):
        offsets = _offsets(ctx.params)
        return [
            UnitSpec(
                f"item{i}",
                fingerprint={"offset": offsets.get(f"item{i}", 0.0), "fails": f"item{i}" in ctx.params.failing_items},
                labels={"item": f"item{i}"},
            )
            for i in range(ctx.params.n_items)
        ]

    def run_unit(self, ctx, unit, out_dir):
        ctx.scratch_dir.mkdir(parents=True, exist_ok=True)  # resumable state, as a long unit keeps
        (ctx.scratch_dir / "started").write_text(unit.name)
        time.sleep(ctx.params.sleep_s)
        if unit.fingerprint["fails"]:
            raise InputError(f"{unit.name}: bad input at frame 7")
        index = int(unit.name.removeprefix("item"))
        values = np.arange(ctx.params.length, dtype=np.float64) * (index + 1) + unit.fingerprint["offset"]
        np.save(out_dir / "values.npy", values)
        return {"mean": float(values.mean())}

"""Double stage: one unit per source unit, multiplying its values by ``factor``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.pipeline.stage import Params, Stage, UnitSpec


@dataclass(frozen=True, kw_only=True)
class DoubleParams(Params):
    factor: float = 2.0


class DoubleStage(Stage):
    name = "double"
    Params = DoubleParams
    inputs = ("source",)
    description = "toy per-unit transform"

    def units(self, ctx):
        source = ctx.input("source")
        return [UnitSpec(name, reads={"source": (name,)}) for name in source.unit_names]

    def run_unit(self, ctx, unit, out_dir):
        values = np.load(ctx.input("source").unit_dir(unit.name) / "values.npy")
        np.save(out_dir / "values.npy", values * ctx.params.factor)
        return {"max": float(values.max() * ctx.params.factor)}

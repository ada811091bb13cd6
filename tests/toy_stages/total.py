"""Total stage: one unit over the whole double entry, plus a stage-level summary file."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from crossbfm.pipeline.stage import Params, Stage


@dataclass(frozen=True, kw_only=True)
class TotalParams(Params):
    label: str = "sum"


class TotalStage(Stage):
    name = "total"
    Params = TotalParams
    inputs = ("double",)
    description = "toy reduction"

    def run_unit(self, ctx, unit, out_dir):
        double = ctx.input("double")
        total = sum(float(np.load(double.unit_dir(n) / "values.npy").sum()) for n in double.unit_names)
        (out_dir / "total.json").write_text(json.dumps({ctx.params.label: total}))
        return {"total": total}

    def finalize(self, ctx, units, out_dir):
        # read back from the unit's published file (the engine hands finalize each unit's folder)
        total = json.loads((units["all"].folder / "total.json").read_text())[ctx.params.label]
        assert total == units["all"].metrics["total"]
        (out_dir / "summary.txt").write_text(f"{ctx.params.label} {total}\n")
        return {"total": total}

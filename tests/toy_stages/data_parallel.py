"""A toy stage whose units train in two processes (torchrun) and whose second rank fails."""

from __future__ import annotations

import os

from crossbfm.errors import InputError
from crossbfm.pipeline.stage import Stage


class FailingRankStage(Stage):
    name = "ranks"
    description = "toy data-parallel unit: rank 1 raises"

    def processes(self, params):
        return 2

    def run_unit(self, ctx, unit, out_dir):
        if os.environ["RANK"] == "1":
            raise InputError(f"unit {unit.name!r}: rank 1 cannot read its share")
        (out_dir / "rank0.txt").write_text("written by rank 0\n")
        return {}

"""The extended stage graph the sweeps run in: the default graph up to the encoder, then the sweep.

``pipeline sweep corruption`` uses it; so does ``pipeline run --graph crossbfm.sweeps.graph:SWEEP_STAGES``.
It lives outside the stage module so that the sweep's content key does not hash the whole registry.
"""

from __future__ import annotations

from crossbfm.pipeline.registry import DEFAULT_STAGES, StageGraph
from crossbfm.stages.sweep import SweepStage

SWEEP_STAGES = tuple(DEFAULT_STAGES[:5]) + (SweepStage,)
"""ingest, retarget, align, label, encoder, sweep."""


def sweep_graph() -> StageGraph:
    return StageGraph(SWEEP_STAGES)

"""The extended stage graphs the sweeps run in: the default graph up to the encoder (or the tracker), then the sweep.

``pipeline sweep corruption`` uses them (:func:`corruption_pipeline` picks one); so does
``pipeline run --graph crossbfm.sweeps.graph:SWEEP_STAGES``. They live outside the stage module so
that the sweep's content key does not hash the whole registry.
"""

from __future__ import annotations

from collections.abc import Callable

from crossbfm.pipeline.engine import Pipeline
from crossbfm.pipeline.registry import DEFAULT_STAGES, StageGraph
from crossbfm.stages.sweep import SweepStage, TrackingSweepStage

_UP_TO_TRACKER = DEFAULT_STAGES[: [stage.name for stage in DEFAULT_STAGES].index("tracker") + 1]
SWEEP_STAGES = (*_UP_TO_TRACKER, SweepStage)
"""The default graph from ingest to the tracker, then the sweep. The sweep does not read the tracker
stage (it never runs here); it is in the graph so that one configuration, ``tracker.*`` settings
included, opens both graphs."""
SWEEP_TRACKING_STAGES = (*_UP_TO_TRACKER, TrackingSweepStage)
"""The same with the sweep's closed-loop tracking columns."""


def sweep_graph(tracking: bool = False) -> StageGraph:
    return StageGraph(SWEEP_TRACKING_STAGES if tracking else SWEEP_STAGES)


def corruption_pipeline(open_graph: Callable[[StageGraph], Pipeline], tracking: bool = True) -> Pipeline:
    """The sweep's pipeline: the tracking graph where ``tracking`` and the workspace's tracker stage is
    up to date for this configuration, the plain graph otherwise (the sweep never trains trackers).

    Args:
        open_graph: Opens the workspace with the configuration in one graph
            (``lambda graph: open_pipeline(workspace, config, overrides, graph)``).
    """
    if tracking:
        pipeline = open_graph(sweep_graph(tracking=True))
        if pipeline.state("tracker").status == "fresh":
            return pipeline
    return open_graph(sweep_graph())

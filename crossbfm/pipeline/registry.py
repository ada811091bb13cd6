"""The ordered stage graph and its lookups."""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from crossbfm.errors import ConfigError
from crossbfm.pipeline.stage import Stage
from crossbfm.stages.align import AlignStage
from crossbfm.stages.encoder import EncoderStage
from crossbfm.stages.evaluate import EvaluateStage
from crossbfm.stages.flow import FlowStage
from crossbfm.stages.ingest import IngestStage
from crossbfm.stages.label import LabelStage
from crossbfm.stages.retarget import RetargetStage
from crossbfm.stages.tracker import TrackerStage

DEFAULT_STAGES: tuple[type[Stage], ...] = (
    IngestStage,
    RetargetStage,
    AlignStage,
    LabelStage,
    EncoderStage,
    FlowStage,
    TrackerStage,
    EvaluateStage,
)


class StageGraph:
    """Stages in execution order; every stage's inputs come earlier in the order."""

    def __init__(self, stages: Sequence[type[Stage]]):
        self.stages = tuple(stages)
        self.names = tuple(s.name for s in self.stages)
        if len(set(self.names)) != len(self.names):
            raise ConfigError(f"duplicate stage names in graph: {self.names}")
        for i, stage in enumerate(self.stages):
            for dep in stage.inputs:
                if dep not in self.names[:i]:
                    raise ConfigError(
                        f"stage {stage.name!r} reads {dep!r}, which is not an earlier stage "
                        f"(order: {', '.join(self.names)})"
                    )

    def __getitem__(self, name: str) -> type[Stage]:
        return self.stages[self.index(name)]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            close = difflib.get_close_matches(name, self.names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown stage {name!r}{hint} (stages: {', '.join(self.names)})") from None

    def downstream(self, name: str) -> list[str]:
        """``name`` and every stage that reads it, directly or not, in order."""
        affected = {name}
        for stage in self.stages[self.index(name) + 1 :]:
            if affected.intersection(stage.inputs):
                affected.add(stage.name)
        return [n for n in self.names if n in affected]

    def upstream(self, name: str) -> list[str]:
        """Every stage ``name`` reads, directly or not, in order (without ``name``)."""
        needed: set[str] = set()
        frontier = list(self[name].inputs)
        while frontier:
            dep = frontier.pop()
            if dep not in needed:
                needed.add(dep)
                frontier.extend(self[dep].inputs)
        return [n for n in self.names if n in needed]


def default_graph() -> StageGraph:
    return StageGraph(DEFAULT_STAGES)

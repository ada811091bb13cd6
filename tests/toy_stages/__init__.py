"""A tiny three-stage graph (source -> double -> total) for engine tests.

Each stage lives in its own module so that editing one stage's code changes only its key.
Units write real files deterministically; ``sleep_s`` slows units down for kill/lock tests.
"""

from toy_stages.double import DoubleStage
from toy_stages.source import SourceStage
from toy_stages.total import TotalStage

STAGES = (SourceStage, DoubleStage, TotalStage)

from crossbfm.pipeline.stage import PlannedStage  # noqa: E402


class ToyPlannedStage(PlannedStage):
    name = "planned"
    inputs = ("total",)
    description = "a stage whose implementation has not landed"


WITH_PLANNED = STAGES + (ToyPlannedStage,)

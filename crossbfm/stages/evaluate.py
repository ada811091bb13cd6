"""Evaluate stage (planned): closed-loop tracking, goal and reward prompting (41-task suite)."""

from __future__ import annotations

from crossbfm.pipeline.stage import PlannedStage


class EvaluateStage(PlannedStage):
    name = "evaluate"
    inputs = ("tracker", "encoder", "label")
    libraries = ("numpy", "torch", "mujoco")
    description = "closed-loop tracking, goal and reward prompting evaluation"

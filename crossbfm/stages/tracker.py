"""Tracker stage (planned): latent-conditioned trackers per robot (MuJoCo + rsl-rl PPO on CPU,
mjlab on GPU), trained on the aligned corpus and its latents."""

from __future__ import annotations

from crossbfm.pipeline.stage import PlannedStage


class TrackerStage(PlannedStage):
    name = "tracker"
    inputs = ("align", "label", "encoder")
    libraries = ("numpy", "torch", "mujoco")
    description = "latent-conditioned tracking policies per robot (rsl-rl PPO / mjlab)"

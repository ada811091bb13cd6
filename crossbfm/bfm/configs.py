"""Configurations of the source models, light to import (no numpy, torch or mujoco): the label
stage's parameters take their defaults from them, and planning a run imports the label stage."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

G1_JOINT_NAMES: tuple[str, ...] = (
    tuple(
        f"{side}_{j}_joint"
        for side in ("left", "right")
        for j in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
    )
    + ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
    + tuple(
        f"{side}_{j}_joint"
        for side in ("left", "right")
        for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
    )
)
"""The 29 actuated G1 joints in BFM-Zero / MuJoCo qpos order."""


def _default_dof_pos_rad() -> tuple[float, ...]:
    by_stem = {"hip_pitch": -0.1, "knee": 0.3, "ankle_pitch": -0.2}
    return tuple(next((v for stem, v in by_stem.items() if stem in name), 0.0) for name in G1_JOINT_NAMES)


@dataclass(frozen=True, kw_only=True)
class G1ObservationConfig:
    """How the G1 observation is built (defaults = BFM-Zero's)."""

    root_angular_velocity_frame: Literal["world", "body"] = "world"
    default_dof_pos_rad: tuple[float, ...] = _default_dof_pos_rad()
    head_parent_body: str = "torso_link"
    head_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.35)
    rate_hz: float = 50.0  # BFM-Zero's control rate (200 Hz simulation, decimation 4)


@dataclass(frozen=True, kw_only=True)
class FBTrainingConfig:
    z_dim: int = 256
    backward_hidden_dim: int = 256
    forward_hidden_dim: int = 512
    forward_hidden_layers: int = 2
    steps: int = 2000
    batch_size: int = 256
    learning_rate: float = 3e-4
    discount: float = 0.98  # per 50 Hz step: a ~1 s horizon
    target_tau: float = 0.01  # Polyak rate of the target networks
    orthonormality_coef: float = 1.0
    normalizer_min_var: float = 1e-4  # floor on fitted variances (features constant in the corpus)
    seed: int = 0
    threads: int = 1

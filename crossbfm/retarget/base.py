"""The one IK task definition both backends solve, and the backend interface.

Per frame, every IK pair ``k`` of the robot config is a weighted frame task: position error
``p_k - p_k*`` [m] with cost ``position_weight`` and orientation error ``log(R_k R_k*^T)`` [rad]
with cost ``orientation_weight``; a posture task pulls every joint towards the standing pose with
cost ``posture_weight``; joint limits are hard; joint speeds are bounded by the robot's
``max_joint_speed_rad_s`` over one frame. Each frame starts from the previous frame's solution
(warm start) and iterates until the step is below ``tolerance_rad`` or ``max_iterations``.
The first frame starts from the standing pose placed at the root target, without speed limits,
and first solves orientations and the root position alone (``orientation_first_iterations``)
before the full task: the orientation-then-position phase that avoids folding limbs into a far
local minimum.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True, kw_only=True)
class IKSettings:
    """Solver settings shared by the backends (all costs unitless)."""

    max_iterations: int = 2
    first_frame_iterations: int = 60
    orientation_first_iterations: int = 20
    tolerance_rad: float = 1e-3
    posture_weight: float = 0.02
    damping: float = 1e-3
    velocity_limits: bool = True


class IKBackend(Protocol):
    """A solver for one robot; ``solve`` keeps its state between frames (warm start)."""

    def reset(self, qpos: np.ndarray) -> None:
        """Start from ``qpos`` ``(nq,)``; the next solve is treated as a first frame."""

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        """Track targets ``(K, 3)`` / ``(K, 3, 3)``; return ``qpos (nq,)`` and iterations used."""

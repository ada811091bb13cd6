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

Optional (mink only): ``self_collision`` adds mink's ``CollisionAvoidanceLimit`` on the geom pairs
between the limbs and the trunk and between limbs (:func:`self_collision_pairs`: where the
retargeted clips' self-contacts are, arms against the trunk first), keeping them at least
``self_collision_distance_m`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from crossbfm.robots.model import RobotModel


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
    self_collision: bool = False
    self_collision_distance_m: float = 0.01


class IKBackend(Protocol):
    """A solver for one robot; ``solve`` keeps its state between frames (warm start)."""

    def reset(self, qpos: np.ndarray) -> None:
        """Start from ``qpos`` ``(nq,)``; the next solve is treated as a first frame."""

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        """Track targets ``(K, 3)`` / ``(K, 3, 3)``; return ``qpos (nq,)`` and iterations used."""


LIMB_ROOTS = ("LeftArm", "RightArm", "LeftUpLeg", "RightUpLeg")
"""Human joints whose IK bodies start a limb (its subtree); the bodies in no limb are the trunk."""


def self_collision_pairs(robot: RobotModel, clearance_m: float) -> list[tuple[list[int], list[int]]]:
    """Collision geom pairs to keep apart, each as ``([geom], [geom])``: every limb's geoms against
    the trunk's and against every other limb's except its mirror arm (arms rarely meet; hands
    against hips and thighs do). Limbs are the subtrees of the :data:`LIMB_ROOTS` IK bodies. Pairs
    closer than ``clearance_m`` in the standing pose are left out: they touch by design (a thigh
    link against the pelvis) and a limit on them would only stiffen the joint between them."""
    import mujoco

    model = robot.model
    humans = [p.human for p in robot.config.ik_pairs]
    geometry = robot.collision

    def in_subtree(body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = int(model.body_parentid[body])
        return False

    limbs = {
        name: [
            int(g)
            for k, g in enumerate(geometry.geom_ids)
            if in_subtree(int(geometry.geom_body[k]), int(robot.ik_body_ids[humans.index(name)]))
        ]
        for name in LIMB_ROOTS
        if name in humans
    }
    limb_geoms = {g for geoms in limbs.values() for g in geoms}
    trunk = [int(g) for g in geometry.geom_ids if int(g) not in limb_geoms]
    names = list(limbs)
    groups = [(limbs[name], trunk) for name in names]
    groups += [(limbs[a], limbs[b]) for i, a in enumerate(names) for b in names[i + 1 :] if {a, b} != {"LeftArm", "RightArm"}]
    data = mujoco.MjData(model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(model, data)
    fromto = np.zeros(6)
    horizon_m = clearance_m + 0.05
    return [
        ([a], [b])
        for group_a, group_b in groups
        for a in group_a
        for b in group_b
        if mujoco.mj_geomDistance(model, data, a, b, horizon_m, fromto) > clearance_m
    ]

"""The mink backend: mink's QP assembly, limits and daqp, with all frame tasks in one task.

mink's ``FrameTask`` costs tens of microseconds of Python per body per iteration (Lie-group
objects); the retargeter tracks 10-14 bodies, so :class:`StackedPointTask` implements mink's ``Task``
interface for all pairs at once: one vectorised error and one ``mj_jac`` per point into a
preallocated ``(6K, nv)`` Jacobian. Errors are world-frame (position, rotation vector), matched
with MuJoCo's world-frame Jacobians.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from crossbfm.errors import CrossBFMError
from crossbfm.retarget.base import IKSettings, self_collision_pairs
from crossbfm.robots.model import RobotModel
from crossbfm.rotations import matrix_to_rotvec


class StackedPointTask(mink.Task):
    """Position tasks of the K IK points and orientation tasks of the bodies that have one, as
    one mink task: error ``(3 Kp + 3 Ko,)`` (positions [m], then rotation vectors [rad])."""

    def __init__(self, robot: RobotModel) -> None:
        pairs = robot.config.ik_pairs
        self.position_pairs = np.array([k for k, p in enumerate(pairs) if p.position_weight > 0])
        self.orientation_pairs = np.array([k for k, p in enumerate(pairs) if p.orientation_weight > 0])
        self.position_bodies = robot.ik_body_ids[self.position_pairs]
        self.orientation_bodies = robot.ik_body_ids[self.orientation_pairs]
        self.offsets_m = robot.ik_offsets_m[self.position_pairs]
        self.full_cost = np.concatenate([
            np.repeat([pairs[k].position_weight for k in self.position_pairs], 3),
            np.repeat([pairs[k].orientation_weight for k in self.orientation_pairs], 3),
        ])
        super().__init__(cost=self.full_cost.copy(), gain=1.0, lm_damping=0.0)
        self.pos_target_w = np.zeros((len(self.position_pairs), 3))
        self.rot_target_w = np.broadcast_to(np.eye(3), (len(self.orientation_pairs), 3, 3)).copy()
        nv = robot.model.nv
        self._jac = np.zeros((len(self.position_pairs) + len(self.orientation_pairs), 3, nv))

    def set_targets(self, pos_w: np.ndarray, rot_w: np.ndarray) -> None:
        """Targets of all K pairs ``(K, 3)`` / ``(K, 3, 3)`` (unused rows are ignored)."""
        self.pos_target_w[:] = pos_w[self.position_pairs]
        self.rot_target_w[:] = rot_w[self.orientation_pairs]

    def set_cost_mask(self, position_mask: np.ndarray | None) -> None:
        """Keep the position cost only of pairs where ``position_mask`` (K,) is true (``None``: all)."""
        cost = self.full_cost.copy()
        if position_mask is not None:
            keep = np.repeat(position_mask[self.position_pairs], 3)
            cost[: keep.size] *= keep
        self.cost = cost

    def _points_w(self, data) -> np.ndarray:
        rot = data.xmat[self.position_bodies].reshape(-1, 3, 3)
        return data.xpos[self.position_bodies] + np.einsum("kij,kj->ki", rot, self.offsets_m)

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        data = configuration.data
        pos_err = self._points_w(data) - self.pos_target_w
        rot = data.xmat[self.orientation_bodies].reshape(-1, 3, 3)
        rot_err = matrix_to_rotvec(rot @ np.swapaxes(self.rot_target_w, -1, -2))
        return np.concatenate([pos_err.reshape(-1), rot_err.reshape(-1)])

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        model, data = configuration.model, configuration.data
        points = self._points_w(data)
        jac = self._jac
        for k, body in enumerate(self.position_bodies):
            mujoco.mj_jac(model, data, jac[k], None, points[k], body)
        first = len(self.position_bodies)
        for k, body in enumerate(self.orientation_bodies):
            mujoco.mj_jacBody(model, data, None, jac[first + k], body)
        return jac.reshape(-1, model.nv)


class MinkBackend:
    """Frame-by-frame differential IK with mink (``solve_ik`` with daqp)."""

    def __init__(self, robot: RobotModel, settings: IKSettings, dt_s: float) -> None:
        pairs = robot.config.ik_pairs
        self.robot, self.settings, self.dt_s = robot, settings, dt_s
        self.configuration = mink.Configuration(robot.model)
        self.points = StackedPointTask(robot)
        self.root_only = np.array([p.point.body == robot.config.root_body for p in pairs])
        self.posture = mink.PostureTask(robot.model, cost=settings.posture_weight)
        self.posture.set_target(robot.standing_qpos)
        self.position_limits = [mink.ConfigurationLimit(robot.model)]
        if settings.self_collision:
            self.position_limits.append(
                mink.CollisionAvoidanceLimit(
                    robot.model,
                    self_collision_pairs(robot, settings.self_collision_distance_m),
                    minimum_distance_from_collisions=settings.self_collision_distance_m,
                    collision_detection_distance=settings.self_collision_distance_m + 0.02,
                )
            )
        speeds = {name: robot.config.max_joint_speed_rad_s for name in robot.joint_names}
        self.all_limits = self.position_limits + (
            [mink.VelocityLimit(robot.model, speeds)] if settings.velocity_limits else []
        )
        self.first = True

    def reset(self, qpos: np.ndarray) -> None:
        self.configuration.update(np.array(qpos, dtype=np.float64))
        self.first = True

    def _iterate(self, iterations: int, dt_s: float, limits) -> int:
        tasks = [self.points, self.posture]
        for it in range(1, iterations + 1):
            try:
                velocity = mink.solve_ik(self.configuration, tasks, dt_s, "daqp", self.settings.damping, limits=limits)
            except mink.NoSolutionFound as exc:
                raise CrossBFMError(f"IK QP has no solution: {exc}") from exc
            self.configuration.integrate_inplace(velocity, dt_s)
            if np.max(np.abs(velocity)) * dt_s < self.settings.tolerance_rad:
                return it
        return iterations

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        self.points.set_targets(pos_w, rot_w)
        settings = self.settings
        if self.first:
            self.first = False
            self.points.set_cost_mask(self.root_only)
            used = self._iterate(settings.orientation_first_iterations, self.dt_s, self.position_limits)
            self.points.set_cost_mask(None)
            used += self._iterate(settings.first_frame_iterations, self.dt_s, self.position_limits)
        else:
            # the speed limit holds over the whole frame: each iteration gets an equal share
            used = self._iterate(settings.max_iterations, self.dt_s / settings.max_iterations, self.all_limits)
        return self.configuration.q.copy(), used

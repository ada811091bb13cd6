"""The mink backend: mink's tasks, limits and configuration, its QP solved by daqp directly.

mink's ``FrameTask`` costs tens of microseconds of Python per body per iteration (Lie-group
objects); the retargeter tracks 10-14 bodies, so :class:`StackedPointTask` implements mink's ``Task``
interface for all pairs at once: one ``mj_jac`` per point (its rotation rows too where the pair has
an orientation task) and MuJoCo's quaternion functions for the rotation errors, written into
preallocated rows. Errors are world-frame (position, rotation vector), matched with MuJoCo's
world-frame Jacobians.

Each iteration solves the QP of ``mink.solve_ik`` (the tasks' weighted residuals stacked into
``H = W^T W + damping``, mink's ``ConfigurationLimit`` and ``VelocityLimit``), with three things done
once instead of per iteration: the stacked ``W`` is one preallocated matrix whose point rows are
overwritten in place and whose posture rows (cost x identity without the free joint) are constant,
so no per-task arrays are built or stacked (the same numbers in the same layout: every step is
bit-identical to stacking mink's per-task residuals); the joint limits are simple bounds on the step
(both mink limits bound one coordinate each, so they are daqp's box constraints, their
intersection computed in numpy); and daqp is called without ``qpsolvers``' problem building and
mink's limit check. Only the self-collision limit, where on, adds general inequality rows.
"""

from __future__ import annotations

import daqp
import mink
import mujoco
import numpy as np

from crossbfm.errors import CrossBFMError
from crossbfm.retarget.base import IKSettings, self_collision_pairs
from crossbfm.robots.model import RobotModel

_UNBOUNDED = 1e30
"""daqp's infinity."""


class StackedPointTask(mink.Task):
    """Position tasks of the K IK points and orientation tasks of the bodies that have one, as
    one mink task: error ``(3 Kp + 3 Ko,)`` (positions [m], then world-frame rotation vectors [rad]).

    Per iteration it costs one ``mj_jac`` per IK point (giving the rotation rows too where the
    pair also has an orientation task), one ``mj_jacBody`` per other orientation and one
    ``mju_mulQuat`` + ``mju_quat2Vel`` per orientation, written into preallocated rows.
    """

    def __init__(self, robot: RobotModel) -> None:
        pairs = robot.config.ik_pairs
        nv = robot.model.nv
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
        self.rows = self.full_cost.size
        self.first_orientation_row = 3 * len(self.position_pairs)
        self.pos_target_w = np.zeros((len(self.position_pairs), 3))
        self.target_quat_inverse = np.tile([1.0, 0.0, 0.0, 0.0], (len(self.orientation_pairs), 1))
        """``(Ko, 4)`` inverses of the orientation targets (``w x y z``)."""
        self._relative_quat = np.empty(4)
        position_rows = {int(pair): slice(3 * i, 3 * i + 3) for i, pair in enumerate(self.position_pairs)}
        orientation_rows = {
            int(pair): slice(self.first_orientation_row + 3 * i, self.first_orientation_row + 3 * i + 3)
            for i, pair in enumerate(self.orientation_pairs)
        }
        self._jacobian_calls = [
            (i, int(robot.ik_body_ids[pair]), position_rows[pair], orientation_rows.get(pair))
            for i, pair in enumerate(self.position_pairs.tolist())
        ] + [(None, int(robot.ik_body_ids[pair]), None, rows) for pair, rows in orientation_rows.items() if pair not in position_rows]
        """``(point, body, position rows, orientation rows)``: one Jacobian call each."""
        self._jacobian_buffer = np.zeros((self.rows, nv))
        self._error_buffer = np.zeros(self.rows)

    def set_targets(self, pos_w: np.ndarray, rot_w: np.ndarray) -> None:
        """Targets of all K pairs ``(K, 3)`` / ``(K, 3, 3)`` (unused rows are ignored)."""
        self.pos_target_w[:] = pos_w[self.position_pairs]
        inverse = self.target_quat_inverse
        for k, pair in enumerate(self.orientation_pairs.tolist()):
            mujoco.mju_mat2Quat(inverse[k], rot_w[pair].reshape(-1))
        np.negative(inverse[:, 1:], out=inverse[:, 1:])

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

    def _error_into(self, data, points_w: np.ndarray, error: np.ndarray) -> None:
        """Position errors, then world-frame rotation vectors of ``R R*^T`` (``q q*^-1`` by MuJoCo's
        quaternion functions, principal angle), written into ``error`` ``(rows,)``."""
        first = self.first_orientation_row
        np.subtract(points_w, self.pos_target_w, out=error[:first].reshape(-1, 3))
        relative, xquat, inverse = self._relative_quat, data.xquat, self.target_quat_inverse
        for k, body in enumerate(self.orientation_bodies.tolist()):
            mujoco.mju_mulQuat(relative, xquat[body], inverse[k])
            mujoco.mju_quat2Vel(error[first + 3 * k : first + 3 * k + 3], relative, 1.0)

    def _jacobian_into(self, model, data, points_w: np.ndarray, jacobian: np.ndarray) -> None:
        """World-frame Jacobian of the error written into ``jacobian`` ``(rows, nv)``."""
        for point, body, position_rows, orientation_rows in self._jacobian_calls:
            rotation = None if orientation_rows is None else jacobian[orientation_rows]
            if point is None:
                mujoco.mj_jacBody(model, data, None, rotation, body)
            else:
                mujoco.mj_jac(model, data, jacobian[position_rows], rotation, points_w[point], body)

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        self._error_into(configuration.data, self._points_w(configuration.data), self._error_buffer)
        return self._error_buffer.copy()

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        data = configuration.data
        self._jacobian_into(configuration.model, data, self._points_w(data), self._jacobian_buffer)
        return self._jacobian_buffer.copy()

    def weighted_residual_into(self, model, data, weighted_jacobian: np.ndarray, weighted_error: np.ndarray) -> None:
        """mink's weighted residual (``cost J`` and ``-cost e``, see ``Task.compute_qp_residual``)
        written into the given rows, the IK points computed once for the error and the Jacobian."""
        points_w = self._points_w(data)
        self._jacobian_into(model, data, points_w, weighted_jacobian)
        weighted_jacobian *= self.cost[:, None]
        self._error_into(data, points_w, weighted_error)
        weighted_error *= self.cost
        np.negative(weighted_error, out=weighted_error)


class MinkBackend:
    """Frame-by-frame differential IK with mink's tasks and limits, solved by daqp."""

    def __init__(self, robot: RobotModel, settings: IKSettings, dt_s: float) -> None:
        pairs = robot.config.ik_pairs
        model = robot.model
        self.robot, self.settings, self.dt_s = robot, settings, dt_s
        self.configuration = mink.Configuration(model)
        self.points = StackedPointTask(robot)
        self.root_only = np.array([p.point.body == robot.config.root_body for p in pairs])
        self.posture = mink.PostureTask(model, cost=settings.posture_weight)
        self.posture.set_target(robot.standing_qpos)
        self.tasks = [self.points, self.posture]
        if np.any((model.jnt_type == mujoco.mjtJoint.mjJNT_BALL) & (model.jnt_limited != 0)):
            raise CrossBFMError(
                f"robot {robot.name!r}: the mink backend bounds hinge and slide joints only; the model has limited ball joints"
            )
        # step bounds [rad or m] of each dof: mink's ConfigurationLimit (gain x distance to the limit)
        position = mink.ConfigurationLimit(model)
        self.limited_dofs = np.asarray(position.indices, dtype=np.int64)  # empty where no joint is limited
        self.limited_qpos = model.jnt_qposadr[model.dof_jntid[self.limited_dofs]]
        self.lower_qpos, self.upper_qpos = position.lower[self.limited_qpos], position.upper[self.limited_qpos]
        self.position_gain = position.gain
        speeds = {name: robot.config.max_joint_speed_rad_s for name in robot.joint_names}
        velocity = mink.VelocityLimit(model, speeds)
        self.speed_dofs = np.asarray(velocity.indices, dtype=np.int64)
        self.max_speed = np.asarray(velocity.limit, dtype=np.float64)
        self.collision = (
            mink.CollisionAvoidanceLimit(
                model,
                self_collision_pairs(robot, settings.self_collision_distance_m),
                minimum_distance_from_collisions=settings.self_collision_distance_m,
                collision_detection_distance=settings.self_collision_distance_m + 0.02,
            )
            if settings.self_collision
            else None
        )
        # the QP's weighted residual rows, stacked as mink.solve_ik stacks them: the IK points', then
        # the posture task's (its weighted Jacobian, cost x identity without the free joint, is constant)
        rows = self.points.rows
        self.weighted_jacobian = np.zeros((rows + model.nv, model.nv))
        self.weighted_jacobian[rows:] = self.posture.cost[:, None] * self.posture.compute_jacobian(self.configuration)
        self.weighted_error = np.zeros(rows + model.nv)
        self._posture_error = np.zeros(model.nv)
        self._free_dofs = np.flatnonzero(model.jnt_type[model.dof_jntid] == mujoco.mjtJoint.mjJNT_FREE)
        self.first = True

    def reset(self, qpos: np.ndarray) -> None:
        self.configuration.update(np.array(qpos, dtype=np.float64))
        self.first = True

    def _velocity(self, dt_s: float, speed_limited: bool) -> np.ndarray:
        """The QP's solution: tangent velocity ``(nv,)`` for one step of ``dt_s``."""
        configuration = self.configuration
        model, data = configuration.model, configuration.data
        nv, point_rows = model.nv, self.points.rows
        weighted, error = self.weighted_jacobian, self.weighted_error
        self.points.weighted_residual_into(model, data, weighted[:point_rows], error[:point_rows])
        # the posture task's residual as mink computes it: q - q* on the manifold, none on the free joint
        posture_error = self._posture_error
        mujoco.mj_differentiatePos(model, posture_error, 1.0, self.posture.target_q, data.qpos)
        posture_error[self._free_dofs] = 0.0
        np.multiply(self.posture.cost, -posture_error, out=error[point_rows:])
        hessian = weighted.T @ weighted
        hessian.flat[:: nv + 1] += self.settings.damping  # both tasks' Levenberg-Marquardt damping is 0
        linear = -(error @ weighted)
        q = data.qpos[self.limited_qpos]
        upper = np.full(nv, _UNBOUNDED)
        lower = np.full(nv, -_UNBOUNDED)
        upper[self.limited_dofs] = self.position_gain * (self.upper_qpos - q)
        lower[self.limited_dofs] = -self.position_gain * (q - self.lower_qpos)
        if speed_limited:
            step = self.max_speed * dt_s
            upper[self.speed_dofs] = np.minimum(upper[self.speed_dofs], step)
            lower[self.speed_dofs] = np.maximum(lower[self.speed_dofs], -step)
        rows = np.zeros((0, nv))
        if self.collision is not None:
            inequality = self.collision.compute_qp_inequalities(configuration, dt_s)
            if not inequality.inactive:
                rows = inequality.G
                upper = np.concatenate([upper, inequality.h])
                lower = np.concatenate([lower, np.full(len(inequality.h), -_UNBOUNDED)])
        step, _, exitflag, _ = daqp.solve(hessian, linear, rows, upper, lower, np.zeros(len(upper), dtype=np.intc))
        if exitflag <= 0:
            raise CrossBFMError(f"IK QP has no solution (daqp exit flag {exitflag})")
        return step / dt_s

    def _iterate(self, iterations: int, dt_s: float, speed_limited: bool) -> int:
        for it in range(1, iterations + 1):
            velocity = self._velocity(dt_s, speed_limited)
            self.configuration.integrate_inplace(velocity, dt_s)
            if np.abs(velocity).max() * dt_s < self.settings.tolerance_rad:
                return it
        return iterations

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        self.points.set_targets(pos_w, rot_w)
        settings = self.settings
        if self.first:
            self.first = False
            self.points.set_cost_mask(self.root_only)
            used = self._iterate(settings.orientation_first_iterations, self.dt_s, False)
            self.points.set_cost_mask(None)
            used += self._iterate(settings.first_frame_iterations, self.dt_s, False)
        else:
            # the speed limit holds over the whole frame: each iteration gets an equal share
            used = self._iterate(settings.max_iterations, self.dt_s / settings.max_iterations, settings.velocity_limits)
        return self.configuration.data.qpos.copy(), used

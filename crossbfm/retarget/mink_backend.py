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

Nothing is allocated per iteration but daqp's solution: the views the point rows are written
through are built once (:meth:`StackedPointTask.rows_writer`), the Hessian, gradient and step
bounds are preallocated and written with numpy's ``out=``, and the speed limit's share of the
bounds is kept per step duration. Every change keeps numpy's and BLAS's order of operations, so
the solution's bits are those of the per-task stacking (a constant posture block added to the
point rows' ``W^T W`` would change them).
"""

from __future__ import annotations

from collections.abc import Callable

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
    ``mju_mulQuat`` + ``mju_quat2Vel`` per orientation, written into preallocated rows through
    views built once per output (:meth:`rows_writer`).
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
        self.set_cost_mask(None)
        self.rows = self.full_cost.size
        self.first_orientation_row = 3 * len(self.position_pairs)
        self.pos_target_w = np.zeros((len(self.position_pairs), 3))
        self.target_quat_inverse = np.tile([1.0, 0.0, 0.0, 0.0], (len(self.orientation_pairs), 1))
        """``(Ko, 4)`` inverses of the orientation targets (``w x y z``)."""
        self._target_quats = list(self.target_quat_inverse)
        self._target_quat_vectors = self.target_quat_inverse[:, 1:]
        self._orientation_pair_list = self.orientation_pairs.tolist()
        self._relative_quat = np.empty(4)
        self._body_pos_w = np.empty((len(self.position_pairs), 3))
        self._body_rot_w = np.empty((len(self.position_pairs), 9))
        self._offsets_w = np.empty((len(self.position_pairs), 3))
        self._points_buffer_w = np.empty((len(self.position_pairs), 3))
        self._jacobian_buffer = np.zeros((self.rows, nv))
        self._error_buffer = np.zeros(self.rows)

    def set_targets(self, pos_w: np.ndarray, rot_w: np.ndarray) -> None:
        """Targets of all K pairs ``(K, 3)`` / ``(K, 3, 3)`` (unused rows are ignored)."""
        np.take(pos_w, self.position_pairs, axis=0, out=self.pos_target_w, mode="clip")
        rot_w = rot_w.reshape(-1, 9)
        mat_to_quat = mujoco.mju_mat2Quat
        for quat, pair in zip(self._target_quats, self._orientation_pair_list, strict=True):
            mat_to_quat(quat, rot_w[pair])
        np.negative(self._target_quat_vectors, out=self._target_quat_vectors)

    def set_cost_mask(self, position_mask: np.ndarray | None) -> None:
        """Keep the position cost only of pairs where ``position_mask`` (K,) is true (``None``: all)."""
        cost = self.full_cost.copy()
        if position_mask is not None:
            keep = np.repeat(position_mask[self.position_pairs], 3)
            cost[: keep.size] *= keep
        self.cost = cost
        self.cost_column = cost[:, None]
        self.negative_cost = -cost
        """``-cost``: the weighted error is ``error x -cost`` (the same bits as ``-(cost x error)``)."""

    def _points_w(self, data) -> np.ndarray:
        """The IK points ``(Kp, 3)`` [m, world], in a buffer overwritten by the next call (the
        gathers take ``mode="clip"``: numpy buffers ``out`` under the default ``"raise"``; the
        indices are valid body ids)."""
        np.take(data.xpos, self.position_bodies, axis=0, out=self._body_pos_w, mode="clip")
        np.take(data.xmat, self.position_bodies, axis=0, out=self._body_rot_w, mode="clip")
        np.einsum("kij,kj->ki", self._body_rot_w.reshape(-1, 3, 3), self.offsets_m, out=self._offsets_w)
        return np.add(self._body_pos_w, self._offsets_w, out=self._points_buffer_w)

    def rows_writer(self, model, data, jacobian: np.ndarray, error: np.ndarray) -> Callable[[], None]:
        """A call that writes the error ``(rows,)`` into ``error`` and its world-frame Jacobian
        ``(rows, nv)`` into ``jacobian`` at ``data``'s pose: rotation errors are those of ``R R*^T``
        (``q q*^-1`` by MuJoCo's quaternion functions, principal angle). Every view it writes
        through is built here, once."""
        first = self.first_orientation_row
        position_rows = {int(pair): slice(3 * i, 3 * i + 3) for i, pair in enumerate(self.position_pairs)}
        orientation_rows = {
            int(pair): slice(first + 3 * i, first + 3 * i + 3) for i, pair in enumerate(self.orientation_pairs)
        }
        points_w = self._points_buffer_w
        position_bodies, orientation_bodies = self.position_bodies.tolist(), self.orientation_bodies.tolist()
        point_jacobians = [
            (jacobian[rows], jacobian[orientation_rows[pair]] if pair in orientation_rows else None, points_w[i], body)
            for i, ((pair, rows), body) in enumerate(zip(position_rows.items(), position_bodies, strict=True))
        ]
        body_jacobians = [
            (jacobian[rows], orientation_bodies[k])
            for k, (pair, rows) in enumerate(orientation_rows.items())
            if pair not in position_rows
        ]
        relative = self._relative_quat
        rotation_errors = [
            (error[rows], data.xquat[body], self.target_quat_inverse[k])
            for k, (rows, body) in enumerate(zip(orientation_rows.values(), orientation_bodies, strict=True))
        ]
        position_error = error[:first].reshape(-1, 3)
        target_w = self.pos_target_w
        mj_jac, mj_jac_body = mujoco.mj_jac, mujoco.mj_jacBody
        mul_quat, quat_to_velocity = mujoco.mju_mulQuat, mujoco.mju_quat2Vel

        def write() -> None:
            self._points_w(data)
            for position, rotation, point_w, body in point_jacobians:
                mj_jac(model, data, position, rotation, point_w, body)
            for rotation, body in body_jacobians:
                mj_jac_body(model, data, None, rotation, body)
            np.subtract(points_w, target_w, out=position_error)
            for rotation_error, body_quat, target_inverse in rotation_errors:
                mul_quat(relative, body_quat, target_inverse)
                quat_to_velocity(rotation_error, relative, 1.0)

        return write

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        self.rows_writer(configuration.model, configuration.data, self._jacobian_buffer, self._error_buffer)()
        return self._error_buffer.copy()

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        self.rows_writer(configuration.model, configuration.data, self._jacobian_buffer, self._error_buffer)()
        return self._jacobian_buffer.copy()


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
        data = self.configuration.data
        self.weighted_jacobian = np.zeros((rows + model.nv, model.nv))
        self.weighted_jacobian[rows:] = self.posture.cost[:, None] * self.posture.compute_jacobian(self.configuration)
        self.weighted_error = np.zeros(rows + model.nv)
        self._write_point_rows = self.points.rows_writer(
            model, data, self.weighted_jacobian[:rows], self.weighted_error[:rows]
        )
        self._posture_error = np.zeros(model.nv)
        self._negative_posture_cost = -self.posture.cost
        self._free_dof_rows = rows + np.flatnonzero(model.jnt_type[model.dof_jntid] == mujoco.mjtJoint.mjJNT_FREE)
        self._speed_bounds: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        """Per step duration [s]: the bounds on the step of dofs without a joint limit, and of the
        limited dofs (``+-inf`` where no speed limit applies), for :meth:`_bounds`."""
        self._hessian = np.empty((model.nv, model.nv))
        self._hessian_diagonal = self._hessian.reshape(-1)[:: model.nv + 1]
        self._linear = np.empty(model.nv)
        self._limited_q = np.empty(len(self.limited_dofs))
        self._limit_step = np.empty(len(self.limited_dofs))
        self._upper = np.empty(model.nv)
        self._lower = np.empty(model.nv)
        self._unbounded = (np.full(model.nv, _UNBOUNDED), np.full(model.nv, -_UNBOUNDED))
        self._no_rows = np.zeros((0, model.nv))
        self._sense = np.zeros(model.nv, dtype=np.intc)
        self.first = True

    def reset(self, qpos: np.ndarray) -> None:
        self.configuration.update(np.array(qpos, dtype=np.float64))
        self.first = True

    def _velocity(self, dt_s: float, speed_limited: bool) -> np.ndarray:
        """The QP's solution: tangent velocity ``(nv,)`` for one step of ``dt_s``."""
        model, data = self.configuration.model, self.configuration.data
        point_rows = self.points.rows
        weighted, error = self.weighted_jacobian, self.weighted_error
        self._write_point_rows()
        points = self.points
        np.multiply(weighted[:point_rows], points.cost_column, out=weighted[:point_rows])
        np.multiply(error[:point_rows], points.negative_cost, out=error[:point_rows])
        # the posture task's weighted residual as mink computes it: q - q* on the manifold, none on
        # the free joint (-0: the bits of -(cost x 0))
        posture_error = self._posture_error
        mujoco.mj_differentiatePos(model, posture_error, 1.0, self.posture.target_q, data.qpos)
        np.multiply(posture_error, self._negative_posture_cost, out=error[point_rows:])
        error[self._free_dof_rows] = -0.0
        hessian, linear = self._hessian, self._linear
        np.matmul(weighted.T, weighted, out=hessian)
        # both tasks' Levenberg-Marquardt damping is 0
        np.add(self._hessian_diagonal, self.settings.damping, out=self._hessian_diagonal)
        np.matmul(error, weighted, out=linear)
        np.negative(linear, out=linear)
        upper, lower = self._bounds(data.qpos, dt_s if speed_limited else None)
        rows, sense = self._no_rows, self._sense
        if self.collision is not None:
            inequality = self.collision.compute_qp_inequalities(self.configuration, dt_s)
            if not inequality.inactive:
                rows = inequality.G
                upper = np.concatenate([upper, inequality.h])
                lower = np.concatenate([lower, np.full(len(inequality.h), -_UNBOUNDED)])
                sense = np.zeros(len(upper), dtype=np.intc)
        step, _, exitflag, _ = daqp.solve(hessian, linear, rows, upper, lower, sense)
        if exitflag <= 0:
            raise CrossBFMError(f"IK QP has no solution (daqp exit flag {exitflag})")
        return step / dt_s

    def _bounds(self, qpos: np.ndarray, dt_s: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Upper and lower bounds ``(nv,)`` on the step [rad or m]: mink's ``ConfigurationLimit``
        (gain x distance to the limit) and, for a step of ``dt_s`` (``None``: off),
        ``VelocityLimit`` (max speed x ``dt_s``); the tighter one of the two per dof."""
        if dt_s is None:
            upper_template, lower_template = self._unbounded
        else:
            if dt_s not in self._speed_bounds:
                upper_template, lower_template = (bound.copy() for bound in self._unbounded)
                step = self.max_speed * dt_s
                upper_template[self.speed_dofs] = step
                lower_template[self.speed_dofs] = -step
                self._speed_bounds[dt_s] = upper_template, lower_template
            upper_template, lower_template = self._speed_bounds[dt_s]
        upper, lower, q, limit_step = self._upper, self._lower, self._limited_q, self._limit_step
        limited = self.limited_dofs
        np.copyto(upper, upper_template)
        np.copyto(lower, lower_template)
        np.take(qpos, self.limited_qpos, out=q, mode="clip")
        np.subtract(self.upper_qpos, q, out=limit_step)
        np.multiply(self.position_gain, limit_step, out=limit_step)
        upper[limited] = np.minimum(limit_step, upper_template[limited], out=limit_step)
        np.subtract(q, self.lower_qpos, out=limit_step)
        np.multiply(-self.position_gain, limit_step, out=limit_step)
        lower[limited] = np.maximum(limit_step, lower_template[limited], out=limit_step)
        return upper, lower

    def _iterate(self, iterations: int, dt_s: float, speed_limited: bool) -> int:
        tolerance = self.settings.tolerance_rad
        for it in range(1, iterations + 1):
            velocity = self._velocity(dt_s, speed_limited)
            self.configuration.integrate_inplace(velocity, dt_s)
            if np.abs(velocity).max() * dt_s < tolerance:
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

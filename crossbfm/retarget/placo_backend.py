"""The placo backend: the same task definition (:mod:`crossbfm.retarget.base`) solved by placo.

placo (pinocchio) reads the robot's MJCF or URDF directly. The model handed to it is a kinematic
copy: geoms, meshes and textures are dropped (IK needs none of them) and every IK point becomes a
uniquely named frame (a body name alone can be ambiguous: T1 has a joint and a body both called
``Waist``): a site of the MJCF, made with ``mujoco.MjSpec``, or a link on a fixed joint of the
URDF (:func:`crossbfm.robots.urdf.kinematic_urdf`). Costs map as
placo weight = mink cost squared (mink weights the residual, placo its square norm).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import mujoco
import numpy as np

from crossbfm.errors import ConfigError, CrossBFMError
from crossbfm.retarget.base import IKSettings
from crossbfm.robots.model import RobotModel
from crossbfm.robots.resolve import robot_spec
from crossbfm.robots.urdf import is_urdf, kinematic_urdf, load_urdf
from crossbfm.rotations import matrix_to_quat, quat_to_matrix


def kinematic_mjcf(robot: RobotModel) -> tuple[str, list[str]]:
    """MJCF text of the robot without geometry, plus the frame name of every IK pair."""
    spec = robot_spec(robot.config)
    for collection in (spec.geoms, spec.meshes, spec.textures, spec.materials, spec.hfields):
        for element in list(collection):
            spec.delete(element)
    frames = []
    for k, pair in enumerate(robot.config.ik_pairs):
        name = f"crossbfm_ik_point_{k}"
        spec.body(pair.point.body).add_site(name=name, pos=robot.ik_offsets_m[k].tolist())
        frames.append(name)
    return spec.to_xml(), frames


def _kinematic_model(robot: RobotModel) -> tuple[str, str, list[str]]:
    """(file suffix, text, IK frame names) of the kinematic model placo loads."""
    config = robot.config
    if not is_urdf(config.resolved_model_path):
        return ".xml", *kinematic_mjcf(robot)
    frames = [f"crossbfm_ik_point_{k}" for k in range(len(config.ik_pairs))]
    points = [(f, p.point.body, robot.ik_offsets_m[k]) for k, (f, p) in enumerate(zip(frames, config.ik_pairs, strict=True))]
    urdf = load_urdf(config.resolved_model_path, config.package_folders, config.root_body)
    return ".urdf", kinematic_urdf(urdf, points), frames


class PlacoBackend:
    """Frame-by-frame differential IK with placo's ``KinematicsSolver``."""

    def __init__(self, robot: RobotModel, settings: IKSettings, dt_s: float) -> None:
        import placo

        if settings.self_collision:
            raise ConfigError(
                f"robot {robot.name!r}: self-collision avoidance is a mink-backend option; "
                "use backend 'mink' or self_collision = false"
            )
        self.robot, self.settings, self.dt_s = robot, settings, dt_s
        suffix, text, frames = _kinematic_model(robot)
        flags = placo.Flags.ignore_collisions | (placo.Flags.mjcf if suffix == ".xml" else 0)
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / f"{robot.name}{suffix}"
            path.write_text(text)
            self.wrapper = placo.RobotWrapper(str(path), flags)
        for name in robot.joint_names:
            self.wrapper.set_velocity_limit(name, robot.config.max_joint_speed_rad_s)
        self.joint_offsets = np.array([self.wrapper.get_joint_offset(name) for name in robot.joint_names])
        self.placement_pos, self.placement_rot, self.placement_quat = self._free_joint_placement()
        self.solver = placo.KinematicsSolver(self.wrapper)
        self.solver.mask_fbase(False)
        self.solver.enable_joint_limits(True)
        self.position_tasks, self.orientation_tasks = [], []
        for k, pair in enumerate(robot.config.ik_pairs):
            position = orientation = None
            if pair.position_weight > 0:
                position = self.solver.add_position_task(frames[k], np.zeros(3))
                position.configure(f"position_{k}", "soft", pair.position_weight**2)
            if pair.orientation_weight > 0:
                orientation = self.solver.add_orientation_task(frames[k], np.eye(3))
                orientation.configure(f"orientation_{k}", "soft", pair.orientation_weight**2)
            self.position_tasks.append(position)
            self.orientation_tasks.append(orientation)
        self.position_targets = [(k, task) for k, task in enumerate(self.position_tasks) if task is not None]
        self.orientation_targets = [(k, task) for k, task in enumerate(self.orientation_tasks) if task is not None]
        self.posture = self.solver.add_joints_task()
        standing = dict(zip(robot.joint_names, robot.standing_qpos[robot.joint_qpos_adr].tolist(), strict=True))
        self.posture.set_joints(standing)
        self.posture.configure("posture", "soft", settings.posture_weight**2)
        self.root_pair = np.array([p.point.body == robot.config.root_body for p in robot.config.ik_pairs])
        self.first = True

    def reset(self, qpos: np.ndarray) -> None:
        transform = np.eye(4)
        transform[:3, :3] = quat_to_matrix(np.asarray(qpos[3:7]))
        transform[:3, 3] = qpos[:3]
        self.wrapper.set_T_world_fbase(transform)
        for name, adr in zip(self.robot.joint_names, self.robot.joint_qpos_adr, strict=True):
            self.wrapper.set_joint(name, float(qpos[adr]))
        self.wrapper.update_kinematics()
        self.first = True

    def _free_joint_placement(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, rotation matrix and ``w x y z`` quaternion of the free joint's frame: the root
        pose is that placement times the displacement in ``q[:7]``."""
        state = self.wrapper.state
        q = state.q.copy()
        identity = q.copy()
        identity[:7] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
        state.q = identity
        self.wrapper.update_kinematics()
        transform = self.wrapper.get_T_world_fbase()
        state.q = q
        self.wrapper.update_kinematics()
        return transform[:3, 3].copy(), transform[:3, :3].copy(), matrix_to_quat(transform[:3, :3])

    def _qpos(self) -> np.ndarray:
        """MuJoCo ``qpos`` of placo's state ``q`` (free joint ``x y z qx qy qz qw`` relative to its
        placement, then the joints at their offsets); root quaternion ``w x y z`` with ``w >= 0``."""
        q = self.wrapper.state.q
        qpos = np.empty(self.robot.model.nq)
        qpos[:3] = self.placement_pos + self.placement_rot @ q[:3]
        root_quat = qpos[3:7]
        mujoco.mju_mulQuat(root_quat, self.placement_quat, q[[6, 3, 4, 5]])
        norm = math.sqrt(root_quat @ root_quat)  # np.linalg.norm's formula, without its overhead
        root_quat /= norm if root_quat[0] >= 0 else -norm
        qpos[self.robot.joint_qpos_adr] = q[self.joint_offsets]
        return qpos

    def _iterate(self, iterations: int, dt_s: float, velocity_limits: bool) -> int:
        solver, wrapper, tolerance = self.solver, self.wrapper, self.settings.tolerance_rad
        solver.dt = dt_s
        solver.enable_velocity_limits(velocity_limits)
        previous = wrapper.state.q[7:].copy()
        for it in range(1, iterations + 1):
            try:
                solver.solve(True)
            except RuntimeError as exc:
                raise CrossBFMError(f"placo QP failed: {exc}") from exc
            wrapper.update_kinematics()
            joints = wrapper.state.q[7:]  # a view of the state, which the solve may reallocate
            if np.abs(joints - previous).max() < tolerance:
                return it
            previous = joints.copy()
        return iterations

    def _set_weights(self, position_mask: np.ndarray | None) -> None:
        for k, (task, pair) in enumerate(zip(self.position_tasks, self.robot.config.ik_pairs, strict=True)):
            if task is not None:
                on = position_mask is None or position_mask[k]
                task.configure(f"position_{k}", "soft", pair.position_weight**2 if on else 0.0)

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        for k, task in self.position_targets:
            task.target_world = pos_w[k]
        for k, task in self.orientation_targets:
            task.R_world_frame = rot_w[k]
        settings = self.settings
        if self.first:
            self.first = False
            self._set_weights(self.root_pair)
            used = self._iterate(settings.orientation_first_iterations, self.dt_s, False)
            self._set_weights(None)
            used += self._iterate(settings.first_frame_iterations, self.dt_s, False)
        else:
            used = self._iterate(settings.max_iterations, self.dt_s / settings.max_iterations, settings.velocity_limits)
        return self._qpos(), used

"""A robot config compiled against its MuJoCo model: indices, limits, standing pose, geometry.

:func:`compile_robot` is the one place a config meets its model; it validates every name in the
config (and the signs of the leg, waist and head slots, and that the ``[actuators]`` groups cover
every actuated joint exactly once) before any work starts. A config that does not fit its model is
a :class:`ConfigError` (exit 2): the fix is in the robot's TOML file.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from crossbfm.errors import ConfigError, InputError
from crossbfm.robots.actuators import match_joints
from crossbfm.robots.config import RobotConfig, load_robot
from crossbfm.robots.geometry import CollisionGeometry
from crossbfm.robots.slots import SLOT_INDEX, slot_axis

if TYPE_CHECKING:
    from crossbfm.robots.measuring import MeasuringModel

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A validated robot. Arrays are read-only; ``model`` is the compiled ``mujoco.MjModel``.

    Attributes:
        joint_names: ``(n,)`` actuated (hinge/slide) joints in qpos order.
        joint_qpos_adr / joint_dof_adr: ``(n,)`` their qpos / dof addresses.
        joint_range_rad: ``(n, 2)`` limits; ``joint_limited`` ``(n,)`` which are limited.
        joint_slot: ``(n,)`` slot index of each joint (:data:`JOINT_SLOTS`), ``-1`` if unmapped.
        joint_slot_sign: ``(n,)`` +-1 (0 if unmapped).
        key_body_ids: ``(8,)`` body ids of the key bodies (``-1`` where absent);
            ``key_offsets_m`` ``(8, 3)``; ``key_present`` ``(8,)`` bool.
        standing_qpos: ``(nq,)`` standing pose, root at the origin's XY, lowest point on z = 0.
        ik_body_ids: ``(K,)`` body of each IK pair (config ``ik_pairs`` order).
        ik_offsets_m: ``(K, 3)`` point of each IK pair in its body frame. The ``Hips`` pair
            without an explicit ``offset_m`` sits at the hip centre (the midpoint of the two
            ``UpLeg`` points in the standing pose), where the human Hips joint is, rather than
            at the body origin (G1's pelvis origin is 13 cm above its hip joints).
        collision: The collision geometry (lowest points).
        joint_actuator_group: ``(n,)`` index into ``config.actuators.groups`` of each joint's
            motor group; all ``-1`` when the config has no ``[actuators]``.
    """

    config: RobotConfig
    model: object
    root_body_id: int
    joint_names: tuple[str, ...]
    joint_qpos_adr: np.ndarray
    joint_dof_adr: np.ndarray
    joint_range_rad: np.ndarray
    joint_limited: np.ndarray
    joint_slot: np.ndarray
    joint_slot_sign: np.ndarray
    key_body_ids: np.ndarray
    key_offsets_m: np.ndarray
    key_present: np.ndarray
    standing_qpos: np.ndarray
    ik_body_ids: np.ndarray
    ik_offsets_m: np.ndarray
    collision: CollisionGeometry
    joint_actuator_group: np.ndarray

    @property
    def name(self) -> str:
        return self.config.name

    @cached_property
    def measuring(self) -> MeasuringModel:
        """The model with only the geoms the retargeter's measures read (built on first use, see
        :mod:`crossbfm.robots.measuring`)."""
        from crossbfm.robots.measuring import measuring_model

        return measuring_model(self)

    def body_id(self, name: str) -> int:
        import mujoco

        body_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            names = [self.model.body(i).name for i in range(self.model.nbody)]
            raise InputError(f"robot {self.name!r} ({self.config.source}): model has no body {name!r}; bodies: {names}")
        return body_id

    def point_positions_w(self, data, body_ids: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
        """``(K, 3)`` world positions of body points after ``mj_kinematics`` on ``data``."""
        rot = data.xmat[body_ids].reshape(-1, 3, 3)
        return data.xpos[body_ids] + np.einsum("kij,kj->ki", rot, offsets_m)


def compile_robot(config: RobotConfig | str) -> RobotModel:
    """Load, compile and validate a robot (a config or a registry name)."""
    import mujoco

    if isinstance(config, str):
        config = load_robot(config)
    model = config.load_model()
    where = f"robot {config.name!r} ({config.source})"

    def body(name: str) -> int:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            names = [model.body(i).name for i in range(1, model.nbody)]
            raise ConfigError(f"{where}: model has no body {name!r}; bodies: {names}{_did_you_mean(name, names)}")
        return body_id

    root_id = body(config.root_body)
    root_joints = [j for j in range(model.njnt) if model.jnt_bodyid[j] == root_id]
    if len(root_joints) != 1 or model.jnt_type[root_joints[0]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ConfigError(f"{where}: root body {config.root_body!r} must carry the model's one free joint")
    for point in config.key_bodies + tuple(p.point for p in config.ik_pairs):
        if point is not None:
            body(point.body)

    actuated = [
        j for j in range(model.njnt) if model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    ]
    joint_names = tuple(model.joint(j).name for j in actuated)
    slot = np.full(len(actuated), -1, dtype=np.int64)
    sign = np.zeros(len(actuated), dtype=np.int64)
    for js in config.joint_slots:
        if js.joint not in joint_names:
            raise ConfigError(
                f"{where}: [joints] names {js.joint!r}, which the model lacks; joints: {list(joint_names)}"
                f"{_did_you_mean(js.joint, joint_names)}"
            )
        slot[joint_names.index(js.joint)] = SLOT_INDEX[js.slot]
        sign[joint_names.index(js.joint)] = js.sign
    qpos_adr = model.jnt_qposadr[actuated].copy()
    joint_range = model.jnt_range[actuated].copy()
    limited = model.jnt_limited[actuated].astype(bool)

    standing = model.qpos0.copy()
    root_qpos = model.jnt_qposadr[root_joints[0]]
    standing[root_qpos : root_qpos + 7] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    for joint, angle in config.standing_pose_rad:
        if joint not in joint_names:
            raise ConfigError(
                f"{where}: [standing_pose] names {joint!r}, which the model lacks; joints: {list(joint_names)}"
                f"{_did_you_mean(joint, joint_names)}"
            )
        i = joint_names.index(joint)
        if limited[i] and not joint_range[i, 0] <= angle <= joint_range[i, 1]:
            raise ConfigError(f"{where}: [standing_pose] {joint} = {angle} rad is outside {joint_range[i].tolist()}")
        standing[qpos_adr[i]] = angle

    _check_slot_signs(config, model, actuated, root_id)
    if config.actuators is None:
        actuator_group = np.full(len(joint_names), -1, dtype=np.int64)
    else:
        actuator_group = np.array(match_joints(config.actuators, joint_names, where), dtype=np.int64)
    collision = CollisionGeometry(model)
    data = mujoco.MjData(model)
    data.qpos[:] = standing
    mujoco.mj_kinematics(model, data)
    lowest = collision.lowest_point_z(data.geom_xpos[None], data.geom_xmat[None])[0]
    standing[root_qpos + 2] = -lowest

    arrays = [qpos_adr, model.jnt_dofadr[actuated].copy(), joint_range, limited, slot, sign, standing]
    key_ids = np.array([body(p.body) if p else -1 for p in config.key_bodies])
    key_offsets = np.array([p.offset_m if p else (0.0, 0.0, 0.0) for p in config.key_bodies])
    key_present = key_ids >= 0
    ik_ids = np.array([body(p.point.body) for p in config.ik_pairs])
    ik_offsets = _ik_offsets(config, model, standing, ik_ids)
    for array in arrays + [key_ids, key_offsets, key_present, ik_ids, ik_offsets, actuator_group]:
        array.setflags(write=False)
    return RobotModel(
        config,
        model,
        root_id,
        joint_names,
        arrays[0],
        arrays[1],
        joint_range,
        limited,
        slot,
        sign,
        key_ids,
        key_offsets,
        key_present,
        standing,
        ik_ids,
        ik_offsets,
        collision,
        actuator_group,
    )


def _ik_offsets(config: RobotConfig, model, standing_qpos: np.ndarray, ik_ids: np.ndarray) -> np.ndarray:
    """``(K, 3)`` IK points in their body frames; the Hips pair defaults to the hip centre."""
    import mujoco

    offsets = np.array([p.point.offset_m for p in config.ik_pairs], dtype=np.float64)
    humans = [p.human for p in config.ik_pairs]
    if "Hips" not in humans or not {"LeftUpLeg", "RightUpLeg"} <= set(humans):
        return offsets
    hips = humans.index("Hips")
    if any(config.ik_pairs[hips].point.offset_m):
        return offsets
    data = mujoco.MjData(model)
    data.qpos[:] = standing_qpos
    mujoco.mj_kinematics(model, data)
    points = []
    for side in ("LeftUpLeg", "RightUpLeg"):
        k = humans.index(side)
        points.append(data.xpos[ik_ids[k]] + data.xmat[ik_ids[k]].reshape(3, 3) @ offsets[k])
    centre = 0.5 * (points[0] + points[1])
    body_rot = data.xmat[ik_ids[hips]].reshape(3, 3)
    offsets[hips] = body_rot.T @ (centre - data.xpos[ik_ids[hips]])
    return offsets


def _check_slot_signs(config: RobotConfig, model, actuated: list[int], root_id: int) -> None:
    """Leg, waist and head slots: ``sign * joint axis`` must point along the slot's axis in the zero pose.

    A waist joint whose subtree holds the feet (the trunk is the root, the legs hang below the
    joint) turns the legs instead of the torso, which reverses its sense.
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    feet = {model.body(p.body).id for p in (config.key_body("left_foot"), config.key_body("right_foot")) if p}
    where = f"robot {config.name!r} ({config.source})"
    for js in config.joint_slots:
        axis_name = slot_axis(js.slot)
        if axis_name is None:
            continue
        j = model.joint(js.joint).id
        axis_w = data.xaxis[j]
        alignment = float(axis_w[_AXIS_INDEX[axis_name]])
        if abs(alignment) < 0.7:
            raise ConfigError(
                f"{where}: joint {js.joint!r} (slot {js.slot}) turns about {np.round(axis_w, 3).tolist()} in the "
                f"zero pose, not about the slot's {axis_name} axis"
            )
        expected = 1 if alignment > 0 else -1
        if js.slot.startswith("waist") and _subtree_holds(model, model.jnt_bodyid[j], feet):
            expected = -expected
        if js.sign != expected:
            raise ConfigError(
                f"{where}: joint {js.joint!r} maps to slot {js.slot!r} with sign {js.sign}, but its axis "
                f"{np.round(axis_w, 3).tolist()} needs sign {expected}"
            )


def _did_you_mean(name: str, choices) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _subtree_holds(model, body_id: int, targets: set[int]) -> bool:
    for target in targets:
        b = target
        while b > 0:
            if b == body_id:
                return True
            b = model.body_parentid[b]
    return False

"""A registry robot as an mjlab entity: its MJCF made mjlab-ready, its ``[actuators]`` as PD actuators.

:func:`robot_entity_cfg` turns any robot config (``crossbfm/robots/configs/``) into an
``mjlab.entity.EntityCfg``: one ``BuiltinPositionActuatorCfg`` per ``[actuators]`` group (gains
derived in :mod:`crossbfm.robots.actuators`), the config's standing pose as the initial state, and a
``spec_fn`` (:func:`mjlab_spec`) that loads the resolved MJCF (or URDF, with its free joint) and
edits it for mjlab:

- the MJCF's own actuators, keyframes, world-body geoms (floors) and world-body lights are deleted
  (mjlab adds its actuators, initial-state keyframe, terrain and lights);
- joint ``actuatorfrcrange`` limits are cleared, so the group's ``effort_limit_nm`` is the one torque
  limit; ``<option>`` is reset to MuJoCo's defaults (mjlab's ``SimulationCfg`` sets the physics);
- unnamed geoms are named ``f"{body}_geom{i}"`` (``i`` counts the body's geoms in MJCF order), so
  mjlab's regex-based geom configs can address them;
- geoms of Menagerie's collision group (3) that collide with nothing (Apollo's, which collide only
  through ``<pair>``s in its scene.xml) get ``conaffinity = 1``: they touch the terrain, not each
  other. Every other collision setting is the MJCF's own;
- an IMU: gyro ``imu_ang_vel`` and velocimeter ``imu_lin_vel`` (the names mjlab's tracking
  observations read as ``robot/imu_*``) on the root body's one site named ``*imu*`` (G1's
  ``imu_in_pelvis``, as in mjlab's own G1), or on a new site ``<root>_imu`` at the root body's origin.
"""

from __future__ import annotations

import functools
import re

import mujoco
from mjlab.actuator import BuiltinPositionActuatorCfg
from mjlab.entity import EntityArticulationInfoCfg, EntityCfg
from mjlab.utils.spec import non_default_option_fields

from crossbfm.errors import ConfigError, InputError
from crossbfm.robots.actuators import ActuatorSpec
from crossbfm.robots.config import RobotConfig
from crossbfm.robots.model import RobotModel, compile_robot
from crossbfm.robots.resolve import robot_spec

IMU_LIN_VEL_SENSOR = "imu_lin_vel"
IMU_ANG_VEL_SENSOR = "imu_ang_vel"
SOFT_JOINT_POS_LIMIT_FACTOR = 0.9
"""Soft joint limits at 90% of the range, as mjlab's G1."""

_COLLISION_GROUP = 3


def robot_entity_cfg(config: RobotConfig | RobotModel) -> EntityCfg:
    """The mjlab entity of a robot (a config is compiled first; raises :class:`ConfigError` without an
    ``[actuators]`` table). A fresh, independent ``EntityCfg`` on every call."""
    model = _compiled(config)
    motors = _actuator_spec(model.config)
    actuators = tuple(
        BuiltinPositionActuatorCfg(
            target_names_expr=group.joints,
            stiffness=motors.stiffness_nm_per_rad(group),
            damping=motors.damping_nm_s_per_rad(group),
            effort_limit=group.effort_limit_nm,
            armature=group.armature_kg_m2,
        )
        for group in motors.groups
    )
    qpos = model.standing_qpos
    root = model.model.jnt_qposadr[model.model.body_jntadr[model.root_body_id]]
    init_state = EntityCfg.InitialStateCfg(
        pos=tuple(float(x) for x in qpos[root : root + 3]),
        rot=tuple(float(x) for x in qpos[root + 3 : root + 7]),
        # mjlab matches these keys as prefixes: anchored, so each names exactly one joint
        joint_pos={
            f"{re.escape(j)}$": float(qpos[a]) for j, a in zip(model.joint_names, model.joint_qpos_adr, strict=True)
        },
        joint_vel={".*": 0.0},
    )
    return EntityCfg(
        init_state=init_state,
        spec_fn=functools.partial(_edited_spec, model.config),
        articulation=EntityArticulationInfoCfg(
            actuators=actuators, soft_joint_pos_limit_factor=SOFT_JOINT_POS_LIMIT_FACTOR
        ),
    )


def action_scale(config: RobotConfig | RobotModel) -> dict[str, float]:
    """Joint name -> PD-target offset [rad] per unit action, ``0.25 * effort_limit / kp``."""
    model = _compiled(config)
    motors = _actuator_spec(model.config)
    return {
        joint: motors.action_scale_rad(motors.groups[g])
        for joint, g in zip(model.joint_names, model.joint_actuator_group, strict=True)
    }


def foot_geom_names(config: RobotConfig | RobotModel) -> tuple[str, ...]:
    """Names (in :func:`mjlab_spec`) of the collision geoms on the left_foot / right_foot key bodies,
    for foot-friction randomisation."""
    if isinstance(config, RobotModel):
        config = config.config
    spec = mjlab_spec(config)
    feet = [p.body for p in (config.key_body("left_foot"), config.key_body("right_foot")) if p is not None]
    names = tuple(g.name for foot in feet for g in spec.body(foot).geoms if g.contype or g.conaffinity)
    if not names:
        raise InputError(f"robot {config.name!r} ({config.source}): no collision geoms on the foot bodies {feet}")
    return names


def mjlab_spec(config: RobotConfig) -> mujoco.MjSpec:
    """The robot's model (:func:`crossbfm.robots.resolve.robot_spec`: its MJCF, or its URDF with a free
    joint), edited for mjlab (what the entity's ``spec_fn`` returns)."""
    return _edited_spec(config)


def _edited_spec(config: RobotConfig) -> mujoco.MjSpec:
    spec = robot_spec(config)
    for element in [*spec.actuators, *spec.keys, *spec.worldbody.geoms, *spec.worldbody.lights]:
        spec.delete(element)
    for joint in spec.joints:
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
    defaults = mujoco.MjSpec().option
    for field in non_default_option_fields(spec.option):
        setattr(spec.option, field, getattr(defaults, field))
    for body in spec.bodies:
        for i, geom in enumerate(body.geoms):
            if not geom.name:
                geom.name = f"{body.name}_geom{i}"
            if geom.group == _COLLISION_GROUP and geom.contype == 0 and geom.conaffinity == 0:
                geom.conaffinity = 1
    _add_imu(spec, config.root_body)
    return spec


def _add_imu(spec: mujoco.MjSpec, root_body: str) -> None:
    missing = [
        (name, kind)
        for name, kind in (
            (IMU_LIN_VEL_SENSOR, mujoco.mjtSensor.mjSENS_VELOCIMETER),
            (IMU_ANG_VEL_SENSOR, mujoco.mjtSensor.mjSENS_GYRO),
        )
        if name not in {s.name for s in spec.sensors}
    ]
    if not missing:
        return
    root = spec.body(root_body)
    imu_sites = [s.name for s in root.sites if "imu" in s.name.lower()]
    site = imu_sites[0] if len(imu_sites) == 1 else root.add_site(name=f"{root_body}_imu").name
    for name, kind in missing:
        spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site)


def _compiled(config: RobotConfig | RobotModel) -> RobotModel:
    return config if isinstance(config, RobotModel) else compile_robot(config)


def _actuator_spec(config: RobotConfig) -> ActuatorSpec:
    if config.actuators is None:
        raise ConfigError(
            f"robot {config.name!r} ({config.source}): no [actuators] table, which a tracker entity needs "
            "(see 'Adding a robot' in crossbfm/robots/README.md)"
        )
    return config.actuators

"""Log a :class:`~crossbfm.viewer.data.ViewClip` to rerun: columnar, one timeline, one blueprint.

Entity layout (``E`` = ``human`` or a robot name)::

    /world/E/...                      one 3D view per embodiment (its origin)
    /world/human/joints, /bones       skeleton points and bone segments per frame
    /world/<robot>/<body>             body transforms per frame (send_columns)
    /world/<robot>/<body>/geom_<i>    the body's visual geoms, static (logged once)
    /quality/<metric>/<robot>         retarget quality per frame
    /latent_cosine/<robot>            cos(z_hat, z*) per frame (with the encoder stage)
    /slots/<slot>/<robot>             canonical joint-slot angles per frame (with align)
    /world/<rollout>/<body>           a tracker's closed-loop rollout (its own 3D view), per control step
    /rollout_joint_error/<rollout>    its joint MAE to the reference [rad] per control step

Every per-frame column is sent with :func:`rerun.send_columns` on the ``frame`` (sequence) and
``time`` (duration) timelines, so a 5,000-frame clip costs one call per entity, not per frame.
Rollouts are at the control rate (50 Hz): the step scored against reference frame ``k`` is at
``time = k / rate`` and on the clip frame ``floor(k * fps / rate)``, so it plays in step with its
reference on either timeline.
"""

from __future__ import annotations

import numpy as np

from crossbfm.robots.kinematics import body_poses_w
from crossbfm.robots.slots import ARM_SLOTS, HEAD_SLOTS, JOINT_SLOTS, LEG_SLOTS, WAIST_SLOTS
from crossbfm.rotations import quat_rotate, quat_to_matrix, wxyz_to_xyzw
from crossbfm.viewer.data import ViewClip
from crossbfm.viewer.geometry import log_geometry

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"
QUALITY_METRICS = ("lowest_point_m", "joint_limit_overshoot_rad")
SLOT_GROUPS = {
    "legs": tuple(s for s in JOINT_SLOTS if s.removeprefix("left_").removeprefix("right_") in LEG_SLOTS),
    "waist": WAIST_SLOTS,
    "arms": tuple(s for s in JOINT_SLOTS if s.removeprefix("left_").removeprefix("right_") in ARM_SLOTS),
    "head": HEAD_SLOTS,
}


def _indexes(view: ViewClip):
    import rerun as rr

    frames = view.human.frame_indices
    return [rr.TimeColumn(FRAME_TIMELINE, sequence=frames), rr.TimeColumn(TIME_TIMELINE, duration=frames / view.fps)]


def _send_scalars(rec, path: str, indexes, values: np.ndarray) -> None:
    import rerun as rr

    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))


def log_human(rec, view: ViewClip, indexes) -> None:
    """Joints as points and bones as 2-point strips, ``J`` points and ``J - 1`` strips per frame."""
    import rerun as rr

    human = view.human
    pos = human.joint_pos_w  # (T, J, 3)
    parents = np.array(human.skeleton.parents[1:])
    bones = np.stack([pos[:, parents], pos[:, 1:]], axis=2)  # (T, J-1, 2, 3)
    num_frames, num_joints = pos.shape[:2]
    rec.log("/world/human/joints", rr.Points3D.from_fields(radii=0.02, colors=[230, 120, 40]), static=True)
    rec.log("/world/human/bones", rr.LineStrips3D.from_fields(radii=0.012, colors=[230, 160, 90]), static=True)
    rec.send_columns(
        "/world/human/joints", indexes=indexes,
        columns=rr.Points3D.columns(positions=pos.reshape(-1, 3)).partition([num_joints] * num_frames),
    )
    rec.send_columns(
        "/world/human/bones", indexes=indexes,
        columns=rr.LineStrips3D.columns(strips=bones.reshape(-1, 2, 3)).partition([num_joints - 1] * num_frames),
    )


def _per_frame_quality(robot_model, qpos: np.ndarray, body_pos_w: np.ndarray, body_quat_w: np.ndarray) -> dict[str, np.ndarray]:
    """``{metric: (T,)}``: lowest collision point [m] (below 0: penetration) and worst joint-limit overshoot [rad]."""
    from crossbfm.robots.geometry import CollisionGeometry

    model = robot_model.model
    body = model.geom_bodyid  # (G,)
    pose_pos = np.concatenate([np.zeros((len(qpos), 1, 3)), body_pos_w], axis=1)[:, body]  # world body at index 0
    pose_quat = np.concatenate([np.tile([1.0, 0, 0, 0], (len(qpos), 1, 1)), body_quat_w], axis=1)[:, body]
    geom_xpos = pose_pos + quat_rotate(pose_quat, np.broadcast_to(model.geom_pos, pose_pos.shape))
    geom_xmat = quat_to_matrix(pose_quat) @ quat_to_matrix(model.geom_quat)
    lowest = CollisionGeometry(model).lowest_point_z(geom_xpos, geom_xmat.reshape(len(qpos), -1, 9))
    joints = qpos[:, robot_model.joint_qpos_adr]
    low, high = robot_model.joint_range_rad[:, 0] - joints, joints - robot_model.joint_range_rad[:, 1]
    overshoot = np.where(robot_model.joint_limited, np.maximum(low, high), 0.0).max(axis=1, initial=0.0)
    return {"lowest_point_m": lowest, "joint_limit_overshoot_rad": np.maximum(overshoot, 0.0)}


def _log_bodies(rec, root: str, model, qpos: np.ndarray, indexes, where: str):
    """Visual geometry once under ``root``, then every body's transform per row of ``qpos``; the poses."""
    import rerun as rr

    poses = body_poses_w(model, qpos, where=where)
    body_entities = {b + 1: name for b, name in enumerate(poses.body_names)}
    for body in log_geometry(rec, root, model, body_entities):
        rec.send_columns(
            f"{root}/{body_entities[body]}", indexes=indexes,
            columns=rr.Transform3D.columns(
                translation=poses.body_pos_w[:, body - 1], quaternion=wxyz_to_xyzw(poses.body_quat_w[:, body - 1])
            ),
        )
    return poses


def log_robot(rec, view: ViewClip, robot_model, indexes) -> None:
    """Geometry once, then every body's transform per frame, then the robot's time series.

    ``robot_model`` is the robot's :class:`~crossbfm.robots.RobotModel` (:func:`compile_robot`).
    """
    robot = robot_model.name
    track = view.robots[robot]
    where = f"clip {view.clip!r} robot {robot!r}"
    poses = _log_bodies(rec, f"/world/{robot}", robot_model.model, track.qpos, indexes, where)
    for metric, values in _per_frame_quality(robot_model, track.qpos, poses.body_pos_w, poses.body_quat_w).items():
        _send_scalars(rec, f"/quality/{metric}/{robot}", indexes, values)
    if track.latent_cosine is not None:
        _send_scalars(rec, f"/latent_cosine/{robot}", indexes, track.latent_cosine)
    if track.slot_pos_rad is not None:
        for s in np.flatnonzero(track.slot_present):
            _send_scalars(rec, f"/slots/{JOINT_SLOTS[s]}/{robot}", indexes, track.slot_pos_rad[:, s])


def log_rollout(rec, view: ViewClip, name: str, robot_model) -> None:
    """A tracker's rollout ``view.rollouts[name]`` as its own embodiment, with its joint error."""
    import rerun as rr

    rollout = view.rollouts[name]
    if not len(rollout.qpos):
        return  # fell on its first step: nothing to show
    steps = rollout.first_frame + np.arange(len(rollout.qpos))  # the reference frames they were scored against
    indexes = [
        rr.TimeColumn(FRAME_TIMELINE, sequence=(steps * view.fps // rollout.rate_hz).astype(np.int64)),
        rr.TimeColumn(TIME_TIMELINE, duration=steps / rollout.rate_hz),
    ]
    where = f"clip {view.clip!r} rollout {name!r}"
    _log_bodies(rec, f"/world/{name}", robot_model.model, rollout.qpos, indexes, where)
    _send_scalars(rec, f"/rollout_joint_error/{name}", indexes, rollout.joint_error_rad)


def blueprint(view: ViewClip):
    """One 3D view per embodiment (each rollout beside its robot's reference) above time-series tabs."""
    import rerun.blueprint as rrb

    embodiments = ["human"]
    for robot in view.robots:
        embodiments += [robot, *(n for n, r in view.rollouts.items() if r.robot == robot)]
    spatial = [rrb.Spatial3DView(origin=f"/world/{e}", name=e, line_grid=True) for e in embodiments]
    panels = [rrb.TimeSeriesView(origin=f"/quality/{m}", name=m) for m in QUALITY_METRICS]
    if view.rollouts:
        panels.insert(0, rrb.TimeSeriesView(origin="/rollout_joint_error", name="rollout joint MAE to its reference [rad]"))
    if any(t.latent_cosine is not None for t in view.robots.values()):
        panels.insert(0, rrb.TimeSeriesView(origin="/latent_cosine", name="latent cosine (z_hat vs z*)"))
    if any(t.slot_pos_rad is not None for t in view.robots.values()):
        panels += [
            rrb.TimeSeriesView(origin="/slots", contents=[f"/slots/{s}/**" for s in slots], name=f"joint slots: {group}")
            for group, slots in SLOT_GROUPS.items()
        ]
    return rrb.Blueprint(
        rrb.Vertical(rrb.Grid(*spatial), rrb.Tabs(*panels), row_shares=[3, 2]),
        collapse_panels=True,
    )


def log_view(rec, view: ViewClip, robot_models: dict | None = None) -> None:
    """Everything of ``view`` into the recording stream ``rec``.

    ``robot_models``: ``{robot: RobotModel}`` already compiled (default: compiled here).
    """
    import rerun as rr

    from crossbfm.robots import compile_robot

    for embodiment in ("human", *view.robots, *view.rollouts):
        rec.log(f"/world/{embodiment}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    indexes = _indexes(view)
    log_human(rec, view, indexes)
    models = dict(robot_models or {})
    for robot in view.robots:
        models[robot] = models.get(robot) or compile_robot(view.robots[robot].config)
        log_robot(rec, view, models[robot], indexes)
    for name, rollout in view.rollouts.items():
        log_rollout(rec, view, name, models.get(rollout.robot) or compile_robot(view.robots[rollout.robot].config))

"""Foot targets on the floor: the human's foot clearance, and the stance-foot lock.

Foot clearance: the robot's foot sole follows the human foot's height above the floor (the lower
of the toe and the heel, scaled by the leg ratio) rather than the scaled ankle. The ankle sits at a
different height above the sole on every robot, so a scaled ankle puts a robot's swing foot
skimming the floor where the human's clears it, and a stance foot above or into it. The target
floor is the 2nd percentile over the clip of the feet's lowest points at the unadjusted targets
(the human floor's definition, :mod:`crossbfm.retarget.ground`), so the targets' height relative
to the pelvis keeps its scale. The knee target moves up or down with its foot, so the shin target
keeps its length and the IK does not split the difference (a swing foot left low and a stance foot
high, which the per-frame ground shift then turns into a swing foot on the floor).

Swing lift: while the human foot is not in contact its clearance is at least ``swing_clearance_m``
(:func:`swing_lift_m`, reached smoothly from the nearest contact frame). Between contacts the
human foot often skims the floor (toe or heel within 2 cm while moving at 1-3 m/s); a robot foot
doing the same slides on the floor, which a tracking controller cannot follow.

Stance-foot lock: for each foot IK pair (``LeftFoot``, ``RightFoot``), while the human foot is in contact:

* the target yaw (heading of the body's forward axis, world z rotation) is held at its value on
  the touchdown frame, by turning the target orientation about the world z axis;
* the target position moves horizontally so that the foot's contact point (the front of the sole,
  where a rigid robot foot pivots when the heel lifts: the human toe stays on the floor then)
  stays at its touchdown position. Height and tilt keep following the human.

At lift-off the correction (yaw angle and horizontal offset) fades linearly to zero over
``release_frames``, so the target never jumps; a touchdown during the fade starts its lock from the
corrected target, which is continuous too.
"""

from __future__ import annotations

import numpy as np

from crossbfm.errors import ConfigError
from crossbfm.retarget.slip import lowest_local_points
from crossbfm.robots.model import RobotModel

FOOT_PAIRS = ("LeftFoot", "RightFoot")
KNEE_PAIRS = ("LeftLeg", "RightLeg")
_SOLE_FRONT_DIRECTIONS_W = np.array([[0.5, 0.1, -1.0], [0.5, -0.1, -1.0]])
"""Support directions (standing robot, facing +x) whose extreme points are the sole's front corners."""


def sole_front_point_b(robot: RobotModel, body: int) -> np.ndarray:
    """``(3,)`` front-centre point of ``body``'s sole in the body frame (standing pose): the mean of
    the collision geometry's extreme points towards front-left-down and front-right-down."""
    import mujoco

    data = mujoco.MjData(robot.model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(robot.model, data)
    geometry = robot.collision
    points = []
    for direction in _SOLE_FRONT_DIRECTIONS_W / np.linalg.norm(_SOLE_FRONT_DIRECTIONS_W, axis=1, keepdims=True):
        best, best_score = None, -np.inf
        for k, g in enumerate(geometry.geom_ids):
            if geometry.geom_body[k] != body:
                continue
            rot = data.geom_xmat[g].reshape(3, 3)
            local = lowest_local_points(geometry, k, (rot.T @ -direction)[None])
            if local is None:
                continue
            point = data.geom_xpos[g] + rot @ local[0]
            if point @ direction > best_score:
                best, best_score = point, point @ direction
        if best is None:
            raise _no_foot_geometry(robot, body)
        points.append(best)
    centre_w = np.mean(points, axis=0)
    rot_b = data.xmat[body].reshape(3, 3)
    return rot_b.T @ (centre_w - data.xpos[body])


def _no_foot_geometry(robot: RobotModel, body: int) -> ConfigError:
    return ConfigError(
        f"robot {robot.name!r} ({robot.config.source}): foot body {robot.model.body(body).name!r} has no collision "
        "geom, which the foot targets need (its sole); add one to the model, or turn off "
        "retarget.foot_clearance and retarget.stance_foot_lock"
    )


def _foot_geometry_b(robot: RobotModel, data, body: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``(collision index, geom position (3,), geom rotation (3, 3))`` of ``body``'s geoms in its frame."""
    rot_b = data.xmat[body].reshape(3, 3)
    geometry = robot.collision
    return [
        (k, rot_b.T @ (data.geom_xpos[g] - data.xpos[body]), rot_b.T @ data.geom_xmat[g].reshape(3, 3))
        for k, g in enumerate(geometry.geom_ids)
        if geometry.geom_body[k] == body
    ]


def _lowest_offset_z(robot: RobotModel, foot: list, point_b: np.ndarray, rot_w: np.ndarray) -> np.ndarray:
    """``(T,)`` height of the foot's lowest collision point above a body point ``point_b`` when the
    body has orientation ``rot_w`` ``(T, 3, 3)``."""
    lowest = np.full(len(rot_w), np.inf)
    for k, pos_b, rot_gb in foot:
        geom_rot = rot_w @ rot_gb  # (T, 3, 3)
        local = lowest_local_points(robot.collision, k, geom_rot[:, 2, :])
        if local is None:
            continue
        z = (rot_w @ (pos_b - point_b))[:, 2] + np.einsum("tj,tj->t", geom_rot[:, 2, :], local)
        lowest = np.minimum(lowest, z)
    return lowest


def follow_foot_clearance(
    robot: RobotModel, pos_w: np.ndarray, rot_w: np.ndarray, clearance_m: np.ndarray
) -> np.ndarray:
    """Foot target heights moved so the foot's lowest point is ``clearance_m`` ``(T, 2)`` above the
    target floor; returns new ``pos_w`` ``(T, K, 3)``."""
    import mujoco

    pos_w = pos_w.copy()
    humans = [p.human for p in robot.config.ik_pairs]
    data = mujoco.MjData(robot.model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(robot.model, data)
    feet = [(side, humans.index(name)) for side, name in enumerate(FOOT_PAIRS) if name in humans]
    offsets = {}
    for side, k in feet:
        foot = _foot_geometry_b(robot, data, int(robot.ik_body_ids[k]))
        if not foot:
            raise _no_foot_geometry(robot, int(robot.ik_body_ids[k]))
        offsets[side] = _lowest_offset_z(robot, foot, robot.ik_offsets_m[k], rot_w[:, k])
    if not feet:
        return pos_w
    floor_z = float(np.percentile(np.concatenate([pos_w[:, k, 2] + offsets[side] for side, k in feet]), 2.0))
    for side, k in feet:
        raised = floor_z + clearance_m[:, side] - offsets[side] - pos_w[:, k, 2]
        pos_w[:, k, 2] += raised
        if KNEE_PAIRS[side] in humans:  # the knee follows, so the shin target keeps its length
            pos_w[:, humans.index(KNEE_PAIRS[side]), 2] += raised
    return pos_w


def swing_lift_m(foot_contact: np.ndarray, lift_m: float, ramp_frames: int) -> np.ndarray:
    """``(T, 2)`` least sole clearance [m] of each foot: 0 on the human's contact frames of that
    foot, rising as a smoothstep of the distance to its nearest contact frame to ``lift_m`` at
    ``ramp_frames`` frames away (no jump, no vertical speed at lift-off and touchdown); ``lift_m``
    throughout for a foot that never touches.

    Args:
        foot_contact: ``(T, 2)`` left/right human foot in contact.
    """
    num_frames = len(foot_contact)
    frames = np.arange(num_frames)
    lift = np.full((num_frames, 2), lift_m)
    for side in range(2):
        contacts = np.flatnonzero(foot_contact[:, side])
        if not contacts.size:
            continue
        after = np.clip(np.searchsorted(contacts, frames), 0, contacts.size - 1)
        before = np.clip(after - 1, 0, contacts.size - 1)
        distance = np.minimum(np.abs(contacts[after] - frames), np.abs(frames - contacts[before]))
        ramp = np.minimum(1.0, distance / max(ramp_frames, 1))
        lift[:, side] = lift_m * ramp**2 * (3.0 - 2.0 * ramp)
    return lift


def _yaw_rad(rot: np.ndarray, forward_b: np.ndarray) -> float:
    forward_w = rot @ forward_b
    return float(np.arctan2(forward_w[1], forward_w[0]))


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def lock_stance_feet(
    robot: RobotModel, pos_w: np.ndarray, rot_w: np.ndarray, foot_contact: np.ndarray, release_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """Targets ``(T, K, 3)`` / ``(T, K, 3, 3)`` with the stance feet locked (new arrays).

    Args:
        foot_contact: ``(T, 2)`` left/right human foot in contact.
        release_frames: Frames over which the correction fades after lift-off (>= 1).
    """
    import mujoco

    pos_w, rot_w = pos_w.copy(), rot_w.copy()
    pairs = robot.config.ik_pairs
    humans = [p.human for p in pairs]
    data = mujoco.MjData(robot.model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(robot.model, data)
    for side, name in enumerate(FOOT_PAIRS):
        if name not in humans:
            continue
        k = humans.index(name)
        body = int(robot.ik_body_ids[k])
        contact_b = sole_front_point_b(robot, body) - robot.ik_offsets_m[k]  # from the IK point, body frame
        forward_b = data.xmat[body].reshape(3, 3).T @ np.array([1.0, 0.0, 0.0])  # the standing robot faces +x
        turn = pairs[k].orientation_weight > 0
        yaw_fix, xy_fix = 0.0, np.zeros(2)  # the correction applied on the current frame
        anchor = None  # (yaw [rad], contact point xy [m]) held since touchdown
        faded_from, since_lift_off = (0.0, np.zeros(2)), release_frames
        for t in range(len(pos_w)):
            rot, pos = rot_w[t, k], pos_w[t, k]
            yaw = _yaw_rad(rot, forward_b)
            if foot_contact[t, side]:
                if anchor is None:  # touchdown: hold the corrected target of this frame
                    turned = _rot_z(yaw_fix) @ rot if turn else rot
                    anchor = (yaw + yaw_fix, pos[:2] + xy_fix + (turned @ contact_b)[:2])
                if turn:
                    yaw_fix = float(np.angle(np.exp(1j * (anchor[0] - yaw))))
                turned = _rot_z(yaw_fix) @ rot if turn else rot
                xy_fix = anchor[1] - pos[:2] - (turned @ contact_b)[:2]
            else:
                if anchor is not None:  # lift-off: fade the last correction out
                    anchor, faded_from, since_lift_off = None, (yaw_fix, xy_fix.copy()), 0
                since_lift_off += 1
                remaining = max(0.0, 1.0 - since_lift_off / release_frames)
                yaw_fix, xy_fix = faded_from[0] * remaining, faded_from[1] * remaining
            if turn:
                rot_w[t, k] = _rot_z(yaw_fix) @ rot
            pos_w[t, k, :2] = pos[:2] + xy_fix
    return pos_w, rot_w

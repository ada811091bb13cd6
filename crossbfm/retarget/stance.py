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
from crossbfm.retarget.robot_poses import PoseFrames, standing_frames
from crossbfm.retarget.slip import lowest_local_points
from crossbfm.robots.model import RobotModel

FOOT_PAIRS = ("LeftFoot", "RightFoot")
KNEE_PAIRS = ("LeftLeg", "RightLeg")
_SOLE_FRONT_DIRECTIONS_W = np.array([[0.5, 0.1, -1.0], [0.5, -0.1, -1.0]])
"""Support directions (standing robot, facing +x) whose extreme points are the sole's front corners."""


def sole_front_point_b(robot: RobotModel, body: int) -> np.ndarray:
    """``(3,)`` front-centre point of ``body``'s sole in the body frame (standing pose): the mean of
    the collision geometry's extreme points towards front-left-down and front-right-down."""
    data = standing_frames(robot)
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


def _foot_geometry_b(robot: RobotModel, data: PoseFrames, body: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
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
    pos_w = pos_w.copy()
    humans = [p.human for p in robot.config.ik_pairs]
    data = standing_frames(robot)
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


def _yaw_rad(rot: np.ndarray, forward_b: np.ndarray) -> np.ndarray:
    """``(T,)`` heading [rad] of the body axis ``forward_b`` under rotations ``rot`` ``(T, 3, 3)``."""
    forward_w = rot @ forward_b
    return np.arctan2(forward_w[:, 1], forward_w[:, 0])


def _rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` rotations about the world z axis by ``angle_rad`` ``(T,)``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    rot = np.zeros((len(angle_rad), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    return rot


def contact_runs(contact: np.ndarray) -> np.ndarray:
    """``(R, 2)`` first frame and one past the last frame of each run of ``True`` in ``contact`` ``(T,)``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[False], contact, [False]]).astype(np.int8)))
    return edges.reshape(-1, 2)


def _stance_corrections(
    pos_w: np.ndarray, rot_w: np.ndarray, contact: np.ndarray, contact_b: np.ndarray, forward_b: np.ndarray,
    turn: bool, release_frames: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Yaw ``(T,)`` [rad] and horizontal ``(T, 2)`` [m] corrections of one foot's targets
    ``pos_w`` ``(T, 3)`` / ``rot_w`` ``(T, 3, 3)``, one contact run at a time.

    A run's anchor (yaw and contact point xy) is its touchdown frame's target corrected by the
    previous frame's correction; inside the run the correction holds the anchor; after it the run's
    last correction fades linearly to zero over ``release_frames``.
    """
    num_frames = len(pos_w)
    yaw_fix, xy_fix = np.zeros(num_frames), np.zeros((num_frames, 2))
    yaw = _yaw_rad(rot_w, forward_b)
    fade = np.maximum(0.0, 1.0 - np.arange(1, num_frames + 1) / release_frames)  # share left, by frames since lift-off
    runs = contact_runs(contact)
    next_starts = np.append(runs[1:, 0], num_frames)
    for (start, stop), next_start in zip(runs, next_starts, strict=True):
        before_yaw = yaw_fix[start - 1 : start] if start > 0 else np.zeros(1)  # the previous frame's correction
        before_xy = xy_fix[start - 1] if start > 0 else np.zeros(2)
        touchdown = slice(start, start + 1)
        turned = _rot_z(before_yaw) @ rot_w[touchdown] if turn else rot_w[touchdown]
        anchor_yaw = yaw[start] + before_yaw[0]
        anchor_xy = pos_w[start, :2] + before_xy + (turned @ contact_b)[0, :2]
        run = slice(start, stop)
        yaw_fix[run] = np.angle(np.exp(1j * (anchor_yaw - yaw[run]))) if turn else before_yaw[0]
        turned = _rot_z(yaw_fix[run]) @ rot_w[run] if turn else rot_w[run]
        xy_fix[run] = anchor_xy - pos_w[run, :2] - (turned @ contact_b)[:, :2]
        share = fade[: next_start - stop]
        yaw_fix[stop:next_start] = yaw_fix[stop - 1] * share
        xy_fix[stop:next_start] = xy_fix[stop - 1] * share[:, None]
    return yaw_fix, xy_fix


def lock_stance_feet(
    robot: RobotModel, pos_w: np.ndarray, rot_w: np.ndarray, foot_contact: np.ndarray, release_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """Targets ``(T, K, 3)`` / ``(T, K, 3, 3)`` with the stance feet locked (new arrays).

    Args:
        foot_contact: ``(T, 2)`` left/right human foot in contact.
        release_frames: Frames over which the correction fades after lift-off (>= 1).
    """
    pos_w, rot_w = pos_w.copy(), rot_w.copy()
    pairs = robot.config.ik_pairs
    humans = [p.human for p in pairs]
    data = standing_frames(robot)
    for side, name in enumerate(FOOT_PAIRS):
        if name not in humans:
            continue
        k = humans.index(name)
        body = int(robot.ik_body_ids[k])
        contact_b = sole_front_point_b(robot, body) - robot.ik_offsets_m[k]  # from the IK point, body frame
        forward_b = data.xmat[body].reshape(3, 3).T @ np.array([1.0, 0.0, 0.0])  # the standing robot faces +x
        turn = pairs[k].orientation_weight > 0
        yaw_fix, xy_fix = _stance_corrections(
            pos_w[:, k], rot_w[:, k], foot_contact[:, side], contact_b, forward_b, turn, release_frames
        )
        if turn:
            rot_w[:, k] = _rot_z(yaw_fix) @ rot_w[:, k]
        pos_w[:, k, :2] += xy_fix
    return pos_w, rot_w

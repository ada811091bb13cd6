"""Hand orientation targets: the human hand's rotation carried onto the robot's hand body.

A hand's orientation is not a function of joint positions (the hand is a leaf of the LAFAN1
tree), so it comes from the hand joint's global rotation. The human's and the robot's forearm
frames are matched by two directions both have: the bone (elbow -> wrist) and the elbow's hinge
axis, signed so that a positive turn flexes the elbow (human: the mean rotation axis of the
elbow over the clip's bent-elbow frames; robot: the forearm body's hinge joint). With ``C`` the
rotation from the robot's forearm frame to the human's (``R_robot_forearm = R_human_forearm C``)
and ``R_0`` the robot hand body's orientation in its forearm frame at zero wrist angles, the
target is ``R_hand_w = R_human_hand_w C R_0``: a straight human wrist maps to zero wrist angles,
and wrist rotations carry over axis for axis.

Only a robot with joints between its ``ForeArm`` and ``Hand`` IK bodies (wrist joints) gets hand
orientation targets; the config gives the ``LeftHand``/``RightHand`` pair an ``orientation_weight``.
"""

from __future__ import annotations

import numpy as np

from crossbfm.datasets.human import HumanMotion
from crossbfm.errors import ConfigError
from crossbfm.retarget.robot_poses import PoseFrames, pose_frames, standing_frames
from crossbfm.robots.model import RobotModel
from crossbfm.rotations import matrix_to_rotvec, quat_to_matrix

_BENT_ELBOW_RAD = 0.5


def _basis(bone: np.ndarray, hinge: np.ndarray) -> np.ndarray:
    """``(3, 3)`` orthonormal columns: bone direction, hinge made orthogonal to it, their cross product."""
    x = bone / np.linalg.norm(bone)
    y = hinge - (hinge @ x) * x
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _human_forearm_basis(human: HumanMotion, side: str) -> np.ndarray:
    """Bone and elbow-hinge basis in the human forearm joint's frame."""
    skeleton = human.skeleton
    arm, fore, hand = (skeleton.index(f"{side}{n}") for n in ("Arm", "ForeArm", "Hand"))
    fore_rot = quat_to_matrix(human.joint_quat_w[:, fore])  # (T, 3, 3)
    bone = np.einsum("tji,tj->ti", fore_rot, human.joint_pos_w[:, hand] - human.joint_pos_w[:, fore])
    elbow = matrix_to_rotvec(np.swapaxes(quat_to_matrix(human.joint_quat_w[:, arm]), -1, -2) @ fore_rot)
    angle = np.linalg.norm(elbow, axis=-1)
    bent = angle > _BENT_ELBOW_RAD
    if not bent.any():
        bent = angle >= np.percentile(angle, 90.0)
    hinge = np.mean(elbow[bent] / angle[bent, None], axis=0)
    return _basis(np.median(bone, axis=0), hinge)


def _robot_arm(robot: RobotModel, side: str) -> tuple[int, int, int] | None:
    """(shoulder pair, forearm pair, hand pair) indices when the robot has wrist joints, else ``None``."""
    humans = [p.human for p in robot.config.ik_pairs]
    names = (f"{side}Arm", f"{side}ForeArm", f"{side}Hand")
    if not all(n in humans for n in names):
        return None
    shoulder, fore, hand = (humans.index(n) for n in names)
    model = robot.model
    fore_body, body = int(robot.ik_body_ids[fore]), int(robot.ik_body_ids[hand])
    wrist_joints = 0
    while body not in (fore_body, 0):
        wrist_joints += int(model.body_jntnum[body])
        body = int(model.body_parentid[body])
    return (shoulder, fore, hand) if body == fore_body and wrist_joints > 0 else None


def _robot_forearm_basis(robot: RobotModel, data: PoseFrames, shoulder: int, fore: int, hand: int) -> np.ndarray:
    """Bone and elbow-hinge basis in the robot forearm body's frame (``data`` at the standing pose)."""
    import mujoco

    model = robot.model
    body = int(robot.ik_body_ids[fore])
    hinges = [j for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body])
              if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    if len(hinges) != 1:
        raise ConfigError(
            f"robot {robot.name!r} ({robot.config.source}): hand orientation needs one elbow hinge on the "
            f"forearm body {model.body(body).name!r}, found {len(hinges)} hinge joints"
        )
    points = robot.point_positions_w(data, robot.ik_body_ids[[shoulder, fore, hand]], robot.ik_offsets_m[[shoulder, fore, hand]])
    rot = data.xmat[body].reshape(3, 3)
    bone = rot.T @ (points[2] - points[1])
    axis = model.jnt_axis[hinges[0]].copy()  # body frame
    # positive flexion brings the wrist towards the shoulder
    turn_w = rot @ axis
    wrist_moves = np.cross(turn_w, points[2] - points[1])
    if wrist_moves @ (points[0] - points[2]) < 0:
        axis = -axis
    return _basis(bone, axis)


def hand_rotation_targets_w(human: HumanMotion, robot: RobotModel) -> dict[int, np.ndarray]:
    """``{pair index: (T, 3, 3)}`` world orientation targets of the robot's hand bodies (robots
    with wrist joints, pairs with an orientation weight)."""
    data = standing_frames(robot)
    humans = [p.human for p in robot.config.ik_pairs]
    out = {}
    for side in ("Left", "Right"):
        name = f"{side}Hand"
        if name not in humans or robot.config.ik_pairs[humans.index(name)].orientation_weight == 0:
            continue
        arm = _robot_arm(robot, side)
        if arm is None:
            raise ConfigError(
                f"robot {robot.name!r} ({robot.config.source}): [[ik]] {name} has an orientation_weight, but no "
                f"joint lies between its ForeArm and Hand bodies (no wrist to turn the hand); set it to 0"
            )
        shoulder, fore, hand = arm
        robot_to_human = _human_forearm_basis(human, side) @ _robot_forearm_basis(robot, data, shoulder, fore, hand).T
        out[hand] = human_hand_rotation(human, name) @ robot_to_human @ _hand_in_forearm_at_zero_wrist(robot, fore, hand)
    return out


def human_hand_rotation(human: HumanMotion, name: str) -> np.ndarray:
    """``(T, 3, 3)`` global rotation of human joint ``name``."""
    return quat_to_matrix(human.joint_quat_w[:, human.skeleton.index(name)])


def _hand_in_forearm_at_zero_wrist(robot: RobotModel, fore: int, hand: int) -> np.ndarray:
    """``(3, 3)`` orientation of the hand body in the forearm body's frame with the wrist joints at 0."""
    model = robot.model
    qpos = robot.standing_qpos.copy()
    fore_body, body = int(robot.ik_body_ids[fore]), int(robot.ik_body_ids[hand])
    while body != fore_body:
        for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
            qpos[model.jnt_qposadr[j]] = 0.0
        body = int(model.body_parentid[body])
    data = pose_frames(robot, qpos)
    fore_rot = data.xmat[fore_body].reshape(3, 3)
    return fore_rot.T @ data.xmat[robot.ik_body_ids[hand]].reshape(3, 3)

"""Human motion -> per-frame IK targets for one robot.

Scale: each human bone is scaled by the ratio of the robot's limb length to the human's, one ratio
per segment class (``leg``: thigh, shank, foot; ``arm``: upper arm, forearm; ``torso``: spine,
neck, head and shoulder blades), measured between the IK points of the robot (standing pose) and
the human joints (median over the clip, the bones are rigid). The two lateral bones get the
ratio that gives the robot's widths, ``hip_width`` (Hips -> UpLeg) and ``shoulder_width``
(Shoulder -> Arm, after the torso-scaled shoulder blades), but never less than the torso ratio. Targets are rebuilt down the human
tree, so every segment keeps its direction and gets the robot's length; the root (Hips) is
scaled by the leg ratio. A robot with the human's proportions at a smaller size gets one ratio
everywhere; a wide-hipped robot keeps its feet apart instead of crossing them.

Orientation targets come from anatomical frames built from joint positions (x forward, y left,
z up), so they do not depend on the source's joint-frame conventions: the pelvis (hips line and
the trunk axis Hips -> Neck), the chest (shoulder line and Spine -> Neck) and the feet (ankle ->
toe, turned about the shank plane). A foot's neutral pitch (the toe sits lower than the ankle) is
measured on the frames where the foot is flat on the ground and removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.datasets.human import HumanMotion
from crossbfm.robots.model import RobotModel

LEG_BONES = ("LeftLeg", "LeftFoot", "LeftToe", "RightLeg", "RightFoot", "RightToe")
ARM_BONES = ("LeftForeArm", "LeftHand", "RightForeArm", "RightHand")
HIP_BONES = ("LeftUpLeg", "RightUpLeg")
CLAVICLE_BONES = ("LeftArm", "RightArm")
KEY_BODY_HUMAN = ("LeftLeg", "LeftFoot", "LeftForeArm", "LeftHand", "RightLeg", "RightFoot", "RightForeArm", "RightHand")
"""Human joint of each key body, in :data:`KEY_BODIES` order (knee, foot, elbow, arm tip)."""


@dataclass(frozen=True)
class BodyScales:
    """Robot / human length ratios per segment class (unitless)."""

    leg: float
    arm: float
    torso: float
    hip_width: float
    shoulder_width: float

    def to_json(self) -> dict[str, float]:
        return {k: round(getattr(self, k), 6) for k in ("leg", "arm", "torso", "hip_width", "shoulder_width")}

    def of_bone(self, joint: str) -> float:
        """Ratio of the bone ending at human joint ``joint``."""
        if joint in LEG_BONES:
            return self.leg
        if joint in ARM_BONES:
            return self.arm
        if joint in HIP_BONES:
            return self.hip_width
        if joint in CLAVICLE_BONES:
            return self.shoulder_width
        return self.torso


@dataclass(frozen=True)
class IKTargets:
    """Per-frame targets of the robot's IK points, in config ``ik_pairs`` order.

    Attributes:
        pos_w: ``(T, K, 3)`` target positions [m].
        rot_w: ``(T, K, 3, 3)`` target orientations (identity where the pair has no orientation).
        scales: The length ratios used.
    """

    pos_w: np.ndarray
    rot_w: np.ndarray
    scales: BodyScales


def _chain_length(points: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    return sum(np.linalg.norm(points[b] - points[a], axis=-1) for a, b in zip(names[:-1], names[1:], strict=True))


def _lengths(points: dict[str, np.ndarray]) -> dict[str, float]:
    """Median leg, arm and torso lengths [m] from named points ``(..., 3)`` (absent names skipped)."""
    out = {}
    sides = [s for s in ("Left", "Right") if all(f"{s}{n}" in points for n in ("UpLeg", "Leg", "Foot"))]
    if sides:
        out["leg"] = float(np.median(np.mean([_chain_length(points, (f"{s}UpLeg", f"{s}Leg", f"{s}Foot")) for s in sides], 0)))
    sides = [s for s in ("Left", "Right") if all(f"{s}{n}" in points for n in ("Arm", "ForeArm", "Hand"))]
    if sides:
        out["arm"] = float(np.median(np.mean([_chain_length(points, (f"{s}Arm", f"{s}ForeArm", f"{s}Hand")) for s in sides], 0)))
    if "LeftArm" in points and "RightArm" in points:
        mid = 0.5 * (points["LeftArm"] + points["RightArm"])
        out["torso"] = float(np.median(np.linalg.norm(mid - points["Hips"], axis=-1)))
        out["shoulder_width"] = float(np.median(np.linalg.norm(points["LeftArm"] - points["RightArm"], axis=-1)))
    if "LeftUpLeg" in points and "RightUpLeg" in points:
        out["hip_width"] = float(np.median(np.linalg.norm(points["LeftUpLeg"] - points["RightUpLeg"], axis=-1)))
    return out


def robot_ik_points_w(robot: RobotModel, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """World positions ``(3,)`` of the robot's IK points at ``qpos``, keyed by human joint."""
    import mujoco

    data = mujoco.MjData(robot.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(robot.model, data)
    positions = robot.point_positions_w(data, robot.ik_body_ids, robot.ik_offsets_m)
    return {p.human: positions[i] for i, p in enumerate(robot.config.ik_pairs)}


def compute_scales(human: HumanMotion, robot: RobotModel) -> BodyScales:
    """Length ratios robot / human per segment class; a class the robot lacks uses the leg ratio."""
    names = human.skeleton.joint_names
    points = {n: human.joint_pos_w[:, i] for i, n in enumerate(names)}
    human_lengths = _lengths(points)
    robot_lengths = _lengths(robot_ik_points_w(robot, robot.standing_qpos))
    leg = robot_lengths["leg"] / human_lengths["leg"]
    ratio = {k: robot_lengths[k] / human_lengths[k] for k in robot_lengths if k in human_lengths}
    torso = ratio.get("torso", leg)
    shoulder_width = torso
    if "shoulder_width" in robot_lengths:
        # the shoulder blades (Spine2 -> Shoulder) keep the torso ratio; the clavicles
        # (Shoulder -> Arm) take up the rest of the robot's shoulder width
        blades = np.median(np.linalg.norm(points["LeftShoulder"] - points["RightShoulder"], axis=-1))
        clavicles = np.median(
            np.linalg.norm(points["LeftArm"] - points["LeftShoulder"], axis=-1)
            + np.linalg.norm(points["RightArm"] - points["RightShoulder"], axis=-1)
        )
        shoulder_width = (robot_lengths["shoulder_width"] - torso * blades) / clavicles
    # never narrower than the torso ratio: the IK points are joint centres inside the robot's
    # shoulders and hips, and pulling the limbs in further drives them into the trunk
    return BodyScales(
        leg=leg, arm=ratio.get("arm", leg), torso=torso,
        hip_width=max(torso, ratio.get("hip_width", torso)), shoulder_width=float(max(torso, shoulder_width)),
    )


def scaled_joint_positions_w(human: HumanMotion, scales: BodyScales) -> np.ndarray:
    """``(T, J, 3)`` human joints with every bone rescaled to the robot's proportions [m]."""
    skeleton = human.skeleton
    pos = human.joint_pos_w
    out = np.empty_like(pos)
    out[:, 0] = scales.leg * pos[:, 0]
    for j in range(1, skeleton.num_joints):
        parent = skeleton.parents[j]
        out[:, j] = out[:, parent] + scales.of_bone(skeleton.joint_names[j]) * (pos[:, j] - pos[:, parent])
    return out


def _frame(x_hint: np.ndarray | None, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` right-handed frames from a y axis and a z hint (made orthogonal to y)."""
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    z = z - np.sum(z * y, axis=-1, keepdims=True) * y
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def anatomical_frames_w(human: HumanMotion, foot_contact: np.ndarray) -> dict[str, np.ndarray]:
    """``(T, 3, 3)`` frames (columns x forward, y left, z up) of Hips, Spine2, LeftFoot, RightFoot.

    Args:
        foot_contact: ``(T, 2)`` left/right foot flat on the ground (the feet's neutral pitch is
            measured there).
    """
    p = {n: human.joint_pos_w[:, i] for i, n in enumerate(human.skeleton.joint_names)}
    pelvis = _frame(None, p["LeftUpLeg"] - p["RightUpLeg"], p["Neck"] - p["Hips"])
    frames = {
        "Hips": pelvis,
        "Spine2": _frame(None, p["LeftArm"] - p["RightArm"], p["Neck"] - p["Spine"]),
    }
    for k, side in enumerate(("Left", "Right")):
        forward = p[f"{side}Toe"] - p[f"{side}Foot"]
        forward = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
        shank = p[f"{side}Leg"] - p[f"{side}Foot"]
        left = np.cross(shank, forward) + 0.05 * pelvis[..., 1]
        left = left - np.sum(left * forward, -1, keepdims=True) * forward
        left = left / np.linalg.norm(left, axis=-1, keepdims=True)
        frame = np.stack([forward, left, np.cross(forward, left)], axis=-1)
        flat = foot_contact[:, k] if foot_contact[:, k].any() else np.ones(len(forward), dtype=bool)
        pitch = float(np.median(np.arcsin(np.clip(-forward[flat, 2], -1, 1))))  # toe below ankle: > 0
        c, s = np.cos(pitch), np.sin(pitch)
        undo_pitch = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # Ry(pitch)^T
        frames[f"{side}Foot"] = frame @ undo_pitch
    return frames


def build_ik_targets(human: HumanMotion, robot: RobotModel, foot_contact: np.ndarray) -> IKTargets:
    """Targets for every IK pair of ``robot`` on every frame of ``human``.

    Orientation targets are the anatomical frame times the robot body's orientation in its
    standing pose (root at identity), so a neutral human posture maps to the standing robot.
    """
    import mujoco

    scales = compute_scales(human, robot)
    scaled = scaled_joint_positions_w(human, scales)
    frames = anatomical_frames_w(human, foot_contact)
    data = mujoco.MjData(robot.model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(robot.model, data)
    pairs = robot.config.ik_pairs
    num_frames = human.num_frames
    pos_w = np.empty((num_frames, len(pairs), 3))
    rot_w = np.broadcast_to(np.eye(3), (num_frames, len(pairs), 3, 3)).copy()
    for k, pair in enumerate(pairs):
        pos_w[:, k] = scaled[:, human.skeleton.index(pair.human)]
        if pair.orientation_weight > 0:
            standing_rot = data.xmat[robot.body_id(pair.point.body)].reshape(3, 3)
            rot_w[:, k] = frames[pair.human] @ standing_rot
    return IKTargets(pos_w=pos_w, rot_w=rot_w, scales=scales)

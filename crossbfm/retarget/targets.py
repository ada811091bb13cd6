"""Human motion -> per-frame IK targets for one robot.

Scale: each human bone is scaled by the ratio of the robot's segment length to the human's, one
ratio per bone class (``per_bone``, the default: ``thigh`` UpLeg -> Leg, ``shin`` Leg -> Foot,
``upper_arm`` Arm -> ForeArm, ``forearm`` ForeArm -> Hand; ``torso``: spine, neck, head and
shoulder blades; the toe bone takes the whole-leg ratio ``leg``), measured between the IK points of
the robot (standing pose) and the human joints (median over the clip, the bones are rigid).
``per_limb`` uses one ratio per limb instead (``leg`` for thigh and shin, ``arm`` for upper arm and
forearm), which bends a robot whose upper arm / forearm ratio differs from a human's at the wrong
place. The two lateral bones get the ratio that gives the robot's widths, ``hip_width`` (Hips ->
UpLeg) and ``shoulder_width`` (Shoulder -> Arm, after the torso-scaled shoulder blades), but never
less than the torso ratio. Targets are rebuilt down the human tree, so every segment keeps its
direction and gets the robot's length; the root (Hips) is scaled by the leg ratio. A robot with
the human's proportions at a smaller size gets one ratio everywhere; a wide-hipped robot keeps its
feet apart instead of crossing them.

Feet (:mod:`crossbfm.retarget.stance`): with ``foot_clearance`` the foot soles follow the human
feet's height above the floor instead of the scaled ankles, and a foot the human has not planted
keeps its sole at least ``swing_clearance_m`` up; with ``stance_foot_lock``, while a human foot is
in contact, the robot foot's target keeps the horizontal position of its contact point and its yaw
from touchdown.

Orientation targets of the trunk and feet come from anatomical frames built from joint positions
(x forward, y left, z up), so they do not depend on the source's joint-frame conventions: the pelvis (hips line and
the trunk axis Hips -> Neck), the chest (shoulder line and Spine -> Neck) and the feet (ankle ->
toe, turned about the shank plane). A foot's neutral pitch (the toe sits lower than the ankle) is
measured on the frames where the foot is flat on the ground and removed. Hands, where the robot
has wrist joints, get the hand joint's rotation (:mod:`crossbfm.retarget.hands`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from crossbfm.datasets.human import HumanMotion
from crossbfm.retarget.ground import HumanGround
from crossbfm.retarget.robot_poses import pose_frames, standing_frames
from crossbfm.robots.model import RobotModel

THIGH_BONES = ("LeftLeg", "RightLeg")
SHIN_BONES = ("LeftFoot", "RightFoot")
TOE_BONES = ("LeftToe", "RightToe")
UPPER_ARM_BONES = ("LeftForeArm", "RightForeArm")
FOREARM_BONES = ("LeftHand", "RightHand")
HAND_FRAMES = ("LeftHand", "RightHand")
"""Hand orientation targets come from the hand joints' rotations (:mod:`crossbfm.retarget.hands`)."""
HIP_BONES = ("LeftUpLeg", "RightUpLeg")
CLAVICLE_BONES = ("LeftArm", "RightArm")
KEY_BODY_HUMAN = ("LeftLeg", "LeftFoot", "LeftForeArm", "LeftHand", "RightLeg", "RightFoot", "RightForeArm", "RightHand")
"""Human joint of each key body, in :data:`KEY_BODIES` order (knee, foot, elbow, arm tip)."""


@dataclass(frozen=True, kw_only=True)
class TargetSettings:
    """How human motion becomes IK targets.

    Attributes:
        bone_scales: ``per_bone`` (a ratio per thigh, shin, upper arm, forearm) or ``per_limb``
            (one ratio per leg and per arm).
        foot_clearance: Foot soles at the human feet's (scaled) height above the floor.
        stance_foot_lock: Hold a stance foot's contact point (horizontal) and yaw from touchdown.
        lock_release_s: After lift-off the lock's correction fades to zero over this time [s].
        swing_clearance_m: With ``foot_clearance``, a foot the human has not planted keeps its sole
            at least this high [m] (0: off), reached ``swing_ramp_s`` [s] from a contact frame.
    """

    bone_scales: Literal["per_bone", "per_limb"] = "per_bone"
    foot_clearance: bool = True
    stance_foot_lock: bool = True
    lock_release_s: float = 0.2
    swing_clearance_m: float = 0.03
    swing_ramp_s: float = 0.13


@dataclass(frozen=True)
class BodyScales:
    """Robot / human length ratios per bone class (unitless); ``leg`` and ``arm`` are whole limbs."""

    leg: float
    arm: float
    thigh: float
    shin: float
    upper_arm: float
    forearm: float
    torso: float
    hip_width: float
    shoulder_width: float

    def to_json(self) -> dict[str, float]:
        return {k: round(getattr(self, k), 6) for k in self.__dataclass_fields__}

    def of_bone(self, joint: str) -> float:
        """Ratio of the bone ending at human joint ``joint``."""
        if joint in THIGH_BONES:
            return self.thigh
        if joint in SHIN_BONES:
            return self.shin
        if joint in TOE_BONES:
            return self.leg
        if joint in UPPER_ARM_BONES:
            return self.upper_arm
        if joint in FOREARM_BONES:
            return self.forearm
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
        scaled_joint_pos_w: ``(T, J, 3)`` the human joints rescaled with ``scales``
            (:func:`scaled_joint_positions_w`, before the foot adjustments) [m].
    """

    pos_w: np.ndarray
    rot_w: np.ndarray
    scales: BodyScales
    scaled_joint_pos_w: np.ndarray


def _chain_length(points: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    return sum(np.linalg.norm(points[b] - points[a], axis=-1) for a, b in zip(names[:-1], names[1:], strict=True))


_SEGMENTS = {
    "leg": ("UpLeg", "Leg", "Foot"),
    "thigh": ("UpLeg", "Leg"),
    "shin": ("Leg", "Foot"),
    "arm": ("Arm", "ForeArm", "Hand"),
    "upper_arm": ("Arm", "ForeArm"),
    "forearm": ("ForeArm", "Hand"),
}
"""Limb and bone lengths: chains of human joints, measured on both sides and averaged."""


def _lengths(points: dict[str, np.ndarray]) -> dict[str, float]:
    """Median limb, bone and torso lengths [m] from named points ``(..., 3)`` (absent names skipped)."""
    out = {}
    for segment, chain in _SEGMENTS.items():
        sides = [s for s in ("Left", "Right") if all(f"{s}{n}" in points for n in chain)]
        if sides:
            lengths = [_chain_length(points, tuple(f"{s}{n}" for n in chain)) for s in sides]
            out[segment] = float(np.median(np.mean(lengths, 0)))
    if "LeftArm" in points and "RightArm" in points:
        mid = 0.5 * (points["LeftArm"] + points["RightArm"])
        out["torso"] = float(np.median(np.linalg.norm(mid - points["Hips"], axis=-1)))
        out["shoulder_width"] = float(np.median(np.linalg.norm(points["LeftArm"] - points["RightArm"], axis=-1)))
    if "LeftUpLeg" in points and "RightUpLeg" in points:
        out["hip_width"] = float(np.median(np.linalg.norm(points["LeftUpLeg"] - points["RightUpLeg"], axis=-1)))
    return out


def robot_ik_points_w(robot: RobotModel, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """World positions ``(3,)`` of the robot's IK points at a fixed pose ``qpos`` (its frames are
    kept, :mod:`crossbfm.retarget.robot_poses`), keyed by human joint."""
    positions = robot.point_positions_w(pose_frames(robot, qpos), robot.ik_body_ids, robot.ik_offsets_m)
    return {p.human: positions[i] for i, p in enumerate(robot.config.ik_pairs)}


def compute_scales(human: HumanMotion, robot: RobotModel, bone_scales: str = "per_bone") -> BodyScales:
    """Length ratios robot / human per bone class; a class the robot lacks uses its limb's ratio
    (or the leg ratio); ``bone_scales="per_limb"`` gives each bone its limb's ratio."""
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
    arm = ratio.get("arm", leg)
    per_bone = bone_scales == "per_bone"
    return BodyScales(
        leg=leg, arm=arm,
        thigh=ratio.get("thigh", leg) if per_bone else leg, shin=ratio.get("shin", leg) if per_bone else leg,
        upper_arm=ratio.get("upper_arm", arm) if per_bone else arm, forearm=ratio.get("forearm", arm) if per_bone else arm,
        torso=torso,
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


def human_heel_points_w(human: HumanMotion, ground: HumanGround) -> np.ndarray:
    """``(T, 2, 3)`` left/right heel points [m]: the ankle joint moved down by its median height
    above the floor while the foot is flat (its 5th percentile height where never flat), so a
    flat foot's heel is on the floor (LAFAN1 has no heel joint)."""
    heels = np.empty((human.num_frames, 2, 3))
    for side, name in enumerate(("Left", "Right")):
        ankle = human.joint_pos_w[:, human.skeleton.index(f"{name}Foot")]
        flat = ground.foot_flat[:, side]
        ankle_flat_z = np.median(ankle[flat, 2]) if flat.any() else np.percentile(ankle[:, 2], 5.0)
        heels[:, side] = ankle - np.array([0.0, 0.0, ankle_flat_z - ground.floor_z_m])
    return heels


def human_foot_clearance_m(human: HumanMotion, ground: HumanGround) -> np.ndarray:
    """``(T, 2)`` left/right foot height above the floor [m]: the lower of the toe and the heel
    (:func:`human_heel_points_w`)."""
    toes = human.joint_pos_w[:, [human.skeleton.index("LeftToe"), human.skeleton.index("RightToe")], 2]
    heels = human_heel_points_w(human, ground)[:, :, 2]
    return np.maximum(0.0, np.minimum(toes, heels) - ground.floor_z_m)


def build_ik_targets(
    human: HumanMotion,
    robot: RobotModel,
    ground: HumanGround,
    settings: TargetSettings | None = None,
) -> IKTargets:
    """Targets for every IK pair of ``robot`` on every frame of ``human``.

    Orientation targets are the anatomical frame times the robot body's orientation in its
    standing pose (root at identity), so a neutral human posture maps to the standing robot.

    Args:
        ground: The human's floor and foot contacts (neutral foot pitch, clearance, stance lock).
    """
    from crossbfm.retarget.hands import hand_rotation_targets_w
    from crossbfm.retarget.stance import follow_foot_clearance, lock_stance_feet, swing_lift_m

    settings = settings or TargetSettings()
    scales = compute_scales(human, robot, settings.bone_scales)
    scaled = scaled_joint_positions_w(human, scales)
    frames = anatomical_frames_w(human, ground.foot_flat)
    data = standing_frames(robot)
    pairs = robot.config.ik_pairs
    num_frames = human.num_frames
    pos_w = np.empty((num_frames, len(pairs), 3))
    rot_w = np.broadcast_to(np.eye(3), (num_frames, len(pairs), 3, 3)).copy()
    for k, pair in enumerate(pairs):
        pos_w[:, k] = scaled[:, human.skeleton.index(pair.human)]
        if pair.orientation_weight > 0:
            standing_rot = data.xmat[robot.body_id(pair.point.body)].reshape(3, 3)
            if pair.human not in HAND_FRAMES:
                rot_w[:, k] = frames[pair.human] @ standing_rot
    for k, hand_rot_w in hand_rotation_targets_w(human, robot).items():
        rot_w[:, k] = hand_rot_w
    if settings.foot_clearance:
        clearance_m = scales.leg * human_foot_clearance_m(human, ground)
        if settings.swing_clearance_m > 0:
            ramp_frames = max(1, round(settings.swing_ramp_s * human.fps))
            swing_m = swing_lift_m(ground.foot_contact, settings.swing_clearance_m, ramp_frames)
            clearance_m = np.maximum(clearance_m, swing_m)
        pos_w = follow_foot_clearance(robot, pos_w, rot_w, clearance_m)
    if settings.stance_foot_lock:
        release_frames = max(1, round(settings.lock_release_s * human.fps))
        pos_w, rot_w = lock_stance_feet(robot, pos_w, rot_w, ground.foot_contact, release_frames)
    return IKTargets(pos_w=pos_w, rot_w=rot_w, scales=scales, scaled_joint_pos_w=scaled)

"""The LAFAN1 skeleton as an animation rig: anatomical poses in, LAFAN-style BVH out.

The synthetic corpus (:mod:`crossbfm.datasets.synthetic`) describes motion the way an animator
would: a root trajectory, ankle targets with explicit contact, foot orientation, and rotation
vectors for the spine, neck and arms in *anatomical* frames (every frame axis-aligned with the
world — x forward, y left, z up — when the body stands in the neutral pose facing +x). This module
turns that into a BVH file on the real LAFAN1 skeleton (same 22 joints, offsets in centimetres,
Y-up, ``Zrotation Yrotation Xrotation`` channels), so the corpus is read by the same reader as
real data.

How: each joint ``j`` gets a fixed *neutral* rotation ``N_j`` (found once with
``Rotation.align_vectors`` so its children's LAFAN offsets point along the neutral bone
directions below). An animated global anatomical rotation ``Q_j`` gives the BVH global rotation
``G_j = Q_j N_j`` and the local one ``G_parent^T G_j``. Legs use analytic two-bone IK with the
knee in the plane of the foot's heading, so an ankle target held still during contact is a
planted foot, exactly. Matrices are handled with ``scipy.spatial.transform`` (no quaternions here).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np
from scipy.spatial.transform import Rotation

from crossbfm.datasets.bvh import YUP_TO_ZUP, BvhFile
from crossbfm.datasets.human import Skeleton

# (name, parent, OFFSET in cm, Y-up): the LAFAN1 skeleton (facts from the dataset's files).
LAFAN_JOINTS = (
    ("Hips", -1, (0.0, 0.0, 0.0)),
    ("LeftUpLeg", 0, (0.103456, 1.857829, 10.548507)),
    ("LeftLeg", 1, (43.5, -0.000031, 0.000008)),
    ("LeftFoot", 2, (42.3722, 0.000015, -0.000002)),
    ("LeftToe", 3, (17.299992, -0.000004, 0.0)),
    ("RightUpLeg", 0, (0.10346, 1.857824, -10.548508)),
    ("RightLeg", 5, (43.500042, -0.000019, 0.000004)),
    ("RightFoot", 6, (42.372265, -0.000019, 0.000016)),
    ("RightToe", 7, (17.299999, -0.000001, -0.000006)),
    ("Spine", 0, (6.901965, -2.603734, 0.000001)),
    ("Spine1", 9, (12.588102, 0.000006, -0.000006)),
    ("Spine2", 10, (12.343201, -0.000002, 0.00001)),
    ("Neck", 11, (25.832899, -0.000004, -0.000009)),
    ("Head", 12, (11.766603, 0.000001, 0.000007)),
    ("LeftShoulder", 11, (19.745899, -1.480371, 6.000098)),
    ("LeftArm", 14, (11.284129, -0.000011, -0.000015)),
    ("LeftForeArm", 15, (33.000046, 0.000011, 0.00003)),
    ("LeftHand", 16, (25.20001, 0.000012, 0.0)),
    ("RightShoulder", 11, (19.746092, -1.480375, -6.000075)),
    ("RightArm", 18, (11.284135, -0.00001, -0.000014)),
    ("RightForeArm", 19, (33.000092, 0.000016, 0.000013)),
    ("RightHand", 20, (25.19978, 0.000135, 0.000426)),
)
ANKLE_HEIGHT_M = 0.075
"""Ankle (``*Foot`` joint) height of a flat foot on the ground; the toe joint is then ~1.5 cm up."""
TOE_HEIGHT_M = 0.015
_FOOT_PITCH = np.arcsin((ANKLE_HEIGHT_M - TOE_HEIGHT_M) / 0.173)
# Neutral direction (world, facing +x) of the bone from each joint's parent to the joint.
_NEUTRAL_DIRECTION = {
    "LeftUpLeg": (0, 1, 0),
    "RightUpLeg": (0, -1, 0),
    "Spine": (0, 0, 1),
    "LeftLeg": (0, 0, -1),
    "LeftFoot": (0, 0, -1),
    "LeftToe": (np.cos(_FOOT_PITCH), 0, -np.sin(_FOOT_PITCH)),
    "RightLeg": (0, 0, -1),
    "RightFoot": (0, 0, -1),
    "RightToe": (np.cos(_FOOT_PITCH), 0, -np.sin(_FOOT_PITCH)),
    "Spine1": (0, 0, 1),
    "Spine2": (0, 0, 1),
    "Neck": (0, 0, 1),
    "Head": (0, 0, 1),
    "LeftShoulder": (0, 0.3, 1),
    "RightShoulder": (0, -0.3, 1),
    "LeftArm": (0, 1, 0),
    "RightArm": (0, -1, 0),
    "LeftForeArm": (0, 0.12, -1),
    "RightForeArm": (0, -0.12, -1),
    "LeftHand": (0, 0, -1),
    "RightHand": (0, 0, -1),
}
_LEAF_DIRECTION = {
    "LeftToe": (1, 0, 0),
    "RightToe": (1, 0, 0),
    "Head": (0, 0, 1),
    "LeftHand": (0, 0, -1),
    "RightHand": (0, 0, -1),
}
# Where each joint's local z axis points in the neutral pose, as in LAFAN1 (default: forward).
_Z_AXIS_DIRECTION = {
    "Foot": (0, 0, 1.0),
    "Toe": (0, 0, 1.0),
    "Shoulder": (-1.0, 0, 0),
    "Arm": (-1.0, 0, 0),
    "ForeArm": (-1.0, 0, 0),
    "Hand": (-1.0, 0, 0),
}
LEGS = {
    "Left": ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe"),
    "Right": ("RightUpLeg", "RightLeg", "RightFoot", "RightToe"),
}


@dataclass(frozen=True, eq=False)
class Rig:
    skeleton: Skeleton  # Z-up metres
    neutral: np.ndarray  # (J, 3, 3) N_j
    bones_m: np.ndarray  # (J, 3) neutral world vector parent -> joint


@cache
def lafan_rig() -> Rig:
    names = tuple(j[0] for j in LAFAN_JOINTS)
    parents = tuple(j[1] for j in LAFAN_JOINTS)
    offsets_m = np.array([j[2] for j in LAFAN_JOINTS]) @ YUP_TO_ZUP.T * 0.01
    skeleton = Skeleton(names, parents, offsets_m)
    neutral = np.empty((len(names), 3, 3))
    for j, name in enumerate(names):
        children = skeleton.children(j)
        if children:
            src = offsets_m[list(children)]
            dst = np.array([_NEUTRAL_DIRECTION[names[c]] for c in children], dtype=float)
        else:
            src, dst = np.array([[1.0, 0, 0]]), np.array([_LEAF_DIRECTION[name]], dtype=float)
        dst = dst / np.linalg.norm(dst, axis=1, keepdims=True) * np.linalg.norm(src, axis=1, keepdims=True)
        # the bone (single child) exactly, then the joint's local z axis as close as possible to LAFAN's
        weights = [np.inf] if len(src) == 1 else [1.0] * len(src)
        src = np.vstack([src, [0.0, 0.0, 1.0]])
        dst = np.vstack([dst, _Z_AXIS_DIRECTION.get(name.removeprefix("Left").removeprefix("Right"), (1.0, 0, 0))])
        neutral[j] = Rotation.align_vectors(dst, src, weights=weights + [1.0])[0].as_matrix()
    bones = np.zeros_like(offsets_m)
    for j in range(1, len(names)):
        bones[j] = neutral[parents[j]] @ offsets_m[j]
    return Rig(skeleton, neutral, bones)


@dataclass
class PosePlan:
    """What a behaviour generator fills in, all ``(T, ...)`` in the world frame.

    ``root_euler_zyx`` is (yaw, pitch, roll) [rad] of the pelvis; ``ankle_w[side]`` the ankle target;
    ``foot_yaw/foot_pitch[side]`` the foot heading and toe-up pitch [rad]; ``contact[side]`` marks
    stance frames (the target is held still there); ``rotvec[joint]`` anatomical local rotations.
    """

    root_pos_w: np.ndarray
    root_euler_zyx: np.ndarray
    ankle_w: dict[str, np.ndarray]
    foot_yaw: dict[str, np.ndarray]
    foot_pitch: dict[str, np.ndarray]
    contact: dict[str, np.ndarray]
    rotvec: dict[str, np.ndarray] = field(default_factory=dict)


def _rot(rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _leg_ik(rig: Rig, side: str, hip_w: np.ndarray, plan: PosePlan) -> dict[str, np.ndarray]:
    """Global anatomical rotations ``(T, 3, 3)`` of thigh, shank, foot and toe reaching the ankle target."""
    knee, foot = rig.skeleton.index(LEGS[side][1]), rig.skeleton.index(LEGS[side][2])
    b_thigh, b_shank = rig.bones_m[knee], rig.bones_m[foot]
    l1, l2 = np.linalg.norm(b_thigh), np.linalg.norm(b_shank)
    yaw = plan.foot_yaw[side]
    forward = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
    to_ankle = plan.ankle_w[side] - hip_w
    dist = np.clip(np.linalg.norm(to_ankle, axis=-1), 0.3 * (l1 + l2), (l1 + l2) * (1 - 1e-6))
    u = _unit(to_ankle)
    normal = _unit(np.cross(u, forward))  # knee hinge axis (points right)
    v = np.cross(normal, u)
    cos_hip = np.clip((l1**2 + dist**2 - l2**2) / (2 * l1 * dist), -1, 1)
    knee_w = hip_w + l1 * (cos_hip[:, None] * u + np.sqrt(1 - cos_hip**2)[:, None] * v)
    ankle_w = hip_w + dist[:, None] * u

    def frame(direction: np.ndarray, hinge: np.ndarray) -> np.ndarray:
        return np.stack([direction, np.cross(hinge, direction), hinge], axis=-1)

    result = {}
    for name, start, end, bone in ((LEGS[side][0], hip_w, knee_w, b_thigh), (LEGS[side][1], knee_w, ankle_w, b_shank)):
        bone_dir = _unit(bone)
        hinge0 = _unit(np.array([0.0, -1.0, 0.0]) + bone_dir[1] * bone_dir)  # neutral hinge, orthogonal to the bone
        result[name] = frame(_unit(end - start), normal) @ frame(bone_dir, hinge0).T
    foot_rot = Rotation.from_euler("ZY", np.stack([yaw, -plan.foot_pitch[side]], -1)).as_matrix()
    result[LEGS[side][2]] = foot_rot
    result[LEGS[side][3]] = foot_rot
    return result


def reachable_root_height(rig: Rig, plan: PosePlan, margin_m: float) -> np.ndarray:
    """``(T,)`` highest pelvis height at which both ankle targets stay reachable (minus ``margin_m``)."""
    root_rot = Rotation.from_euler("ZYX", plan.root_euler_zyx).as_matrix()
    cap = np.full(len(plan.root_pos_w), np.inf)
    for side, (up, knee, foot, _) in LEGS.items():
        j = [rig.skeleton.index(n) for n in (up, knee, foot)]
        reach = np.linalg.norm(rig.bones_m[j[1]]) + np.linalg.norm(rig.bones_m[j[2]]) - margin_m
        hip_rel = root_rot @ rig.bones_m[j[0]]
        horizontal = np.linalg.norm(plan.root_pos_w[:, :2] + hip_rel[:, :2] - plan.ankle_w[side][:, :2], axis=-1)
        vertical = np.sqrt(np.clip(reach**2 - horizontal**2, 0.0, None))
        cap = np.minimum(cap, plan.ankle_w[side][:, 2] - hip_rel[:, 2] + vertical)
    return cap


def plan_to_bvh(rig: Rig, plan: PosePlan, fps: float, source: str) -> BvhFile:
    """Solve the pose of every frame and express it as a LAFAN-style BVH (cm, Y-up, ZYX degrees)."""
    names, parents = rig.skeleton.joint_names, rig.skeleton.parents
    num_frames = len(plan.root_pos_w)
    q = np.empty((num_frames, len(names), 3, 3))  # global anatomical rotations
    pos = np.empty((num_frames, len(names), 3))
    q[:, 0] = Rotation.from_euler("ZYX", plan.root_euler_zyx).as_matrix()
    pos[:, 0] = plan.root_pos_w
    leg_joints = {n for leg in LEGS.values() for n in leg}
    for j in range(1, len(names)):
        p = parents[j]
        pos[:, j] = pos[:, p] + q[:, p] @ rig.bones_m[j]
        if names[j] in leg_joints:
            side = "Left" if names[j].startswith("Left") else "Right"
            if names[j] == LEGS[side][0]:
                for leg_joint, rot in _leg_ik(rig, side, pos[:, j], plan).items():
                    q[:, names.index(leg_joint)] = rot
            continue
        local = plan.rotvec.get(names[j])
        q[:, j] = q[:, p] if local is None else q[:, p] @ _rot(local)
    global_bvh = q @ rig.neutral  # G_j = Q_j N_j, (T, J, 3, 3)
    local_bvh = global_bvh.copy()
    local_bvh[:, 1:] = np.swapaxes(global_bvh[:, list(parents[1:])], -1, -2) @ global_bvh[:, 1:]
    local_yup = YUP_TO_ZUP.T @ local_bvh @ YUP_TO_ZUP
    euler_deg = Rotation.from_matrix(local_yup.reshape(-1, 3, 3)).as_euler("ZYX", degrees=True)
    root_cm = plan.root_pos_w @ YUP_TO_ZUP * 100.0  # (C^T p) as rows
    values = np.concatenate([root_cm, euler_deg.reshape(num_frames, -1)], axis=1)
    offsets = np.array([j[2] for j in LAFAN_JOINTS])
    channels = tuple(
        (("Xposition", "Yposition", "Zposition") if j == 0 else ()) + ("Zrotation", "Yrotation", "Xrotation")
        for j in range(len(names))
    )
    end_sites = {j: np.zeros(3) for j in range(len(names)) if not rig.skeleton.children(j)}
    return BvhFile(source, names, parents, offsets, channels, end_sites, 1.0 / fps, values)

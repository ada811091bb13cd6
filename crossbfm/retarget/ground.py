"""Ground handling from contacts: the human's floor and foot contacts, the robot's height.

The human floor is the clip's 2nd percentile of toe height (toes touch the floor in every
LAFAN1 clip). A foot is in contact when its toe is within ``contact_height_m`` of the floor and
moves slower than ``contact_speed_m_s`` horizontally. The robot's lowest collision point is
then placed, frame by frame, at ``scale * max(0, h - deadband)``, where ``h`` is the human's
lowest joint above its floor: on the floor whenever the human touches it (feet, knees, hands,
back), and lifted by the scaled clearance in flight. No penetration and no floating follow by
construction; no per-robot height offset exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.datasets.human import HumanMotion


@dataclass(frozen=True, kw_only=True)
class GroundSettings:
    contact_height_m: float = 0.03
    contact_speed_m_s: float = 0.3
    deadband_m: float = 0.05


@dataclass(frozen=True)
class HumanGround:
    """Per-frame ground facts of a human clip.

    Attributes:
        floor_z_m: Floor height [m] in the human's world.
        clearance_m: ``(T,)`` lowest joint above the floor [m].
        foot_contact: ``(T, 2)`` left/right toe on the floor and still.
        foot_flat: ``(T, 2)`` contact with the ankle low as well (used for neutral foot pitch).
    """

    floor_z_m: float
    clearance_m: np.ndarray
    foot_contact: np.ndarray
    foot_flat: np.ndarray


def analyse_human_ground(human: HumanMotion, settings: GroundSettings) -> HumanGround:
    skeleton = human.skeleton
    toes = [skeleton.index("LeftToe"), skeleton.index("RightToe")]
    ankles = [skeleton.index("LeftFoot"), skeleton.index("RightFoot")]
    pos = human.joint_pos_w
    floor = float(np.percentile(pos[:, toes, 2], 2.0))
    toe_speed = np.linalg.norm(np.gradient(pos[:, toes, :2], human.dt_s, axis=0), axis=-1)  # (T, 2)
    contact = (pos[:, toes, 2] - floor < settings.contact_height_m) & (toe_speed < settings.contact_speed_m_s)
    ankle_low = pos[:, ankles, 2] < np.percentile(pos[:, ankles, 2], 5.0, axis=0) + settings.contact_height_m
    clearance = np.min(pos[:, :, 2], axis=1) - floor
    return HumanGround(floor, clearance, contact, contact & ankle_low)


def ground_heights_m(ground: HumanGround, leg_scale: float, settings: GroundSettings) -> np.ndarray:
    """``(T,)`` height [m] where the robot's lowest point goes on each frame."""
    return leg_scale * np.maximum(0.0, ground.clearance_m - settings.deadband_m)

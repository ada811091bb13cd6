"""The key-body kinematics the reward suite reads, per frame, for any robot.

BFM-Zero's G1 rewards read MuJoCo sensors of the G1 (pelvis height, centre-of-mass velocity, the
torso's up vector, the IMU gyro, wrist and knee heights). Across robots the suite restricts
itself to what every retargeted motion has: the root pose and the 8 key bodies
(:data:`crossbfm.robots.slots.KEY_BODIES`). Velocities are central finite differences of the
root pose (one-sided at clip ends), so features are computed per clip and concatenated after.

Frames: *heading* = root yaw only (z up, x along the root's forward direction on the ground),
as in :mod:`crossbfm.datasets.canonical`. Heights are world z above the ground (z = 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from crossbfm.align.features import time_derivative
from crossbfm.errors import InputError
from crossbfm.robots.slots import KEY_BODY_INDEX
from crossbfm.rotations import heading_quat, quat_rotate_inverse, quat_to_angular_velocity, quat_to_matrix

if TYPE_CHECKING:
    from crossbfm.datasets.robot_motion import RobotMotion

OPTIONAL_HEIGHTS = ("left_arm_tip_height_m", "right_arm_tip_height_m", "left_knee_height_m", "right_knee_height_m")
"""Features a robot may lack (its key body is absent); ``None`` then."""


@dataclass(frozen=True, eq=False)
class RewardFeatures:
    """Per-frame kinematics of ``T`` frames (float64).

    Attributes:
        root_height_m: ``(T,)`` root body height above the ground [m].
        root_lin_vel_heading_m_s: ``(T, 3)`` root linear velocity in the heading frame [m/s].
        root_ang_vel_heading_rad_s: ``(T, 3)`` root angular velocity in the heading frame
            [rad/s]; component z is the yaw rate.
        upright_cos: ``(T,)`` cosine of the root's tilt (z of the root's z axis in the world;
            1 upright, 0 lying, -1 upside down).
        left_arm_tip_height_m / right_arm_tip_height_m: ``(T,)`` wrist heights [m], ``None``
            for a robot without arm tips.
        left_knee_height_m / right_knee_height_m: ``(T,)`` knee heights [m], ``None`` if absent.
    """

    root_height_m: np.ndarray
    root_lin_vel_heading_m_s: np.ndarray
    root_ang_vel_heading_rad_s: np.ndarray
    upright_cos: np.ndarray
    left_arm_tip_height_m: np.ndarray | None
    right_arm_tip_height_m: np.ndarray | None
    left_knee_height_m: np.ndarray | None
    right_knee_height_m: np.ndarray | None

    def __post_init__(self) -> None:
        frames = len(self.root_height_m)
        for field in fields(self):
            value = getattr(self, field.name)
            if value is None and field.name in OPTIONAL_HEIGHTS:
                continue
            expected = (frames, 3) if field.name.startswith("root_") and "vel" in field.name else (frames,)
            if value is None or value.shape != expected:
                shape = None if value is None else value.shape
                raise InputError(f"reward feature {field.name} must be {expected} (T = {frames} frames), got {shape}")
            bad = np.argwhere(~np.isfinite(value))
            if bad.size:
                raise InputError(f"reward feature {field.name} is not finite at frame {int(bad[0, 0])}")

    @property
    def num_frames(self) -> int:
        return len(self.root_height_m)

    @property
    def has_arm_tips(self) -> bool:
        return self.left_arm_tip_height_m is not None and self.right_arm_tip_height_m is not None

    @property
    def arm_tip_heights_m(self) -> np.ndarray | None:
        """``(2T,)`` both wrists' heights [m] (the distribution arm bands are transported on), or ``None``."""
        tips = [h for h in (self.left_arm_tip_height_m, self.right_arm_tip_height_m) if h is not None]
        return np.concatenate(tips) if tips else None

    @property
    def has_knees(self) -> bool:
        return self.left_knee_height_m is not None and self.right_knee_height_m is not None

    @classmethod
    def concatenate(cls, parts: Sequence[RewardFeatures]) -> RewardFeatures:
        """Features of several clips of one robot, in order (all must have the same key bodies)."""
        if not parts:
            raise InputError("cannot concatenate an empty list of reward features")
        values = {}
        for field in fields(cls):
            column = [getattr(part, field.name) for part in parts]
            absent = [value is None for value in column]
            if any(absent) and not all(absent):
                raise InputError(
                    f"reward feature {field.name} is absent in parts {np.flatnonzero(absent).tolist()} only"
                )
            values[field.name] = None if absent[0] else np.concatenate(column)
        return cls(**values)


def reward_features(
    root_pos_w: np.ndarray,
    root_quat_w: np.ndarray,
    key_body_pos_w: np.ndarray,
    key_body_present: np.ndarray,
    fps: float,
) -> RewardFeatures:
    """Features of one clip.

    Args:
        root_pos_w: ``(T, 3)`` root position [m], ground at z = 0.
        root_quat_w: ``(T, 4)`` root orientation, ``wxyz``.
        key_body_pos_w: ``(T, 8, 3)`` key-body positions [m] (any value where absent).
        key_body_present: ``(8,)`` mask (bool or 0/1).
        fps: Frame rate [Hz].
    """
    root_pos_w = np.asarray(root_pos_w, dtype=np.float64)
    root_quat_w = np.asarray(root_quat_w, dtype=np.float64)
    key_body_pos_w = np.asarray(key_body_pos_w, dtype=np.float64)
    num_frames = len(root_pos_w)
    if root_pos_w.shape != (num_frames, 3) or root_quat_w.shape != (num_frames, 4) or num_frames == 0:
        raise InputError(f"root pose must be (T, 3) + (T, 4) with T >= 1, got {root_pos_w.shape} + {root_quat_w.shape}")
    if key_body_pos_w.shape != (num_frames, 8, 3) or np.shape(key_body_present) != (8,):
        raise InputError(
            f"key bodies must be (T, 8, 3) with an (8,) mask, T = {num_frames}; got "
            f"{key_body_pos_w.shape} and {np.shape(key_body_present)}"
        )
    if fps <= 0:
        raise InputError(f"fps must be > 0, got {fps}")
    heading_w = heading_quat(root_quat_w)  # (T, 4)
    lin_vel_w = time_derivative(root_pos_w, fps)
    ang_vel_w = quat_to_angular_velocity(root_quat_w, 1.0 / fps) if num_frames > 1 else np.zeros((1, 3))

    def height(body: str) -> np.ndarray | None:
        index = KEY_BODY_INDEX[body]
        return key_body_pos_w[:, index, 2].copy() if key_body_present[index] else None

    return RewardFeatures(
        root_height_m=root_pos_w[:, 2].copy(),
        root_lin_vel_heading_m_s=quat_rotate_inverse(heading_w, lin_vel_w),
        root_ang_vel_heading_rad_s=quat_rotate_inverse(heading_w, ang_vel_w),
        upright_cos=quat_to_matrix(root_quat_w)[:, 2, 2],
        left_arm_tip_height_m=height("left_arm_tip"),
        right_arm_tip_height_m=height("right_arm_tip"),
        left_knee_height_m=height("left_knee"),
        right_knee_height_m=height("right_knee"),
    )


def motion_features(motion: RobotMotion) -> RewardFeatures:
    """Features of a retargeted clip (:class:`~crossbfm.datasets.robot_motion.RobotMotion`)."""
    try:
        return reward_features(
            motion.root_pos_w, motion.root_quat_w, motion.key_body_pos_w, motion.key_present, motion.fps
        )
    except InputError as exc:
        raise InputError(f"clip {motion.clip!r} robot {motion.robot!r}: {exc}") from None

"""Build the 163-d canonical frames (layout in :mod:`crossbfm.datasets.canonical`) from robot motion."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crossbfm.datasets import canonical as layout
from crossbfm.robots.slots import JOINT_SLOTS, SLOT_INDEX
from crossbfm.rotations import heading_quat, quat_canonical, quat_conj, quat_mul, quat_rotate_inverse


def slot_angles(
    joint_pos: np.ndarray, joint_names: Sequence[str], joint_slots: Sequence
) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles in the 33 canonical slots.

    Args:
        joint_pos: (T, J) robot joint angles [rad], columns named by ``joint_names``.
        joint_slots: The robot's :class:`~crossbfm.robots.config.JointSlot` map
            (``slot_angle = sign * joint_angle + offset_rad``).

    Returns:
        ``(T, 33)`` slot angles (0 where absent) and the ``(33,)`` presence mask.
    """
    column = {name: i for i, name in enumerate(joint_names)}
    angles = np.zeros((joint_pos.shape[0], len(JOINT_SLOTS)))
    present = np.zeros(len(JOINT_SLOTS))
    for mapping in joint_slots:
        slot = SLOT_INDEX[mapping.slot]
        angles[:, slot] = mapping.sign * joint_pos[:, column[mapping.joint]] + mapping.offset_rad
        present[slot] = 1.0
    return angles, present


def canonical_frames(
    *,
    root_pos_w: np.ndarray,
    root_quat_w: np.ndarray,
    key_body_pos_w: np.ndarray,
    key_body_present: np.ndarray,
    slot_pos: np.ndarray,
    slot_present: np.ndarray,
    fps: float,
    scale_m: float,
) -> np.ndarray:
    """Canonical frames (T, 163) float32.

    Args:
        root_pos_w: (T, 3) root position in the world [m], ground at z = 0.
        root_quat_w: (T, 4) root orientation, wxyz.
        key_body_pos_w: (T, 8, 3) key-body positions in the world [m] (any value where absent).
        key_body_present: (8,) mask.
        slot_pos: (T, 33) slot angles [rad]; slot_present: (33,) mask.
        fps: Frame rate [Hz] for the finite differences.
        scale_m: The robot's SCALE [m] (median root height over its corpus).
    """
    num_frames = root_pos_w.shape[0]
    heading_w = heading_quat(root_quat_w)  # (T, 4) yaw-only
    heading_per_body = np.broadcast_to(heading_w[:, None, :], key_body_pos_w.shape[:-1] + (4,))
    key_rel_heading = quat_rotate_inverse(heading_per_body, key_body_pos_w - root_pos_w[:, None, :]) / scale_m
    key_rel_heading = key_rel_heading * key_body_present[None, :, None]
    root_tilt = quat_canonical(quat_mul(quat_conj(heading_w), root_quat_w))
    root_vel_heading = quat_rotate_inverse(heading_w, time_derivative(root_pos_w, fps)) / scale_m

    frames = np.zeros((num_frames, layout.CANONICAL_DIM))
    frames[:, layout.KEY_POS] = key_rel_heading.reshape(num_frames, -1)
    frames[:, layout.KEY_VEL] = time_derivative(key_rel_heading.reshape(num_frames, -1), fps)
    frames[:, layout.KEY_MASK] = key_body_present
    frames[:, layout.ROOT_HEIGHT] = root_pos_w[:, 2:3] / scale_m
    frames[:, layout.ROOT_QUAT] = root_tilt
    frames[:, layout.ROOT_LIN_VEL] = root_vel_heading
    frames[:, layout.JOINT_POS] = slot_pos * slot_present
    frames[:, layout.JOINT_VEL] = time_derivative(slot_pos, fps) * slot_present
    frames[:, layout.JOINT_MASK] = slot_present
    return frames.astype(np.float32)


def time_derivative(values: np.ndarray, fps: float) -> np.ndarray:
    """Central finite difference along time (one-sided at the ends) x ``fps``; 0 for one frame."""
    if values.shape[0] < 2:
        return np.zeros_like(values)
    return np.gradient(values, axis=0) * fps

"""Compare a retargeted motion with another retargeter's output (``g1_reference`` CSV files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crossbfm.errors import InputError
from crossbfm.rotations import xyzw_to_wxyz


def read_reference_csv(path: str | Path, nq: int) -> np.ndarray:
    """``(T, nq)`` MuJoCo qpos from a headerless CSV (root xyz, quat **xyzw**, joints)."""
    path = Path(path)
    try:
        table = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable reference CSV: {exc}") from None
    if table.shape[1] != nq:
        raise InputError(f"{path}: {table.shape[1]} columns, the robot's qpos has {nq}")
    qpos = table.copy()
    qpos[:, 3:7] = xyzw_to_wxyz(table[:, 3:7])
    return qpos


def joint_mae_rad(joint_pos_a: np.ndarray, joint_pos_b: np.ndarray) -> float:
    """Mean absolute joint-angle difference [rad] over the common frames ``(T, n)``."""
    count = min(len(joint_pos_a), len(joint_pos_b))
    return float(np.mean(np.abs(joint_pos_a[:count] - joint_pos_b[:count])))


def align_heading_offset(points_w: np.ndarray, reference_w: np.ndarray) -> np.ndarray:
    """``reference_w`` ``(T, K, 3)`` turned about z and shifted to best fit ``points_w`` (least squares).

    The yaw and the xyz offset are one rigid motion for the whole clip (2D Kabsch on xy, mean on z).
    """
    count = min(len(points_w), len(reference_w))
    a = points_w[:count].reshape(-1, 3)
    b = reference_w[:count].reshape(-1, 3)
    valid = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    a_xy, b_xy = a[valid, :2] - a[valid, :2].mean(0), b[valid, :2] - b[valid, :2].mean(0)
    yaw = np.arctan2(np.sum(b_xy[:, 0] * a_xy[:, 1] - b_xy[:, 1] * a_xy[:, 0]), np.sum(b_xy * a_xy))
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    turned = reference_w[:count] @ rot.T
    offset = np.nanmean((points_w[:count] - turned).reshape(-1, 3)[valid], axis=0)
    return turned + offset


def key_body_positions_w(robot, qpos: np.ndarray) -> np.ndarray:
    """``(T, 8, 3)`` key-body positions of a robot motion (NaN where absent)."""
    import mujoco

    data = mujoco.MjData(robot.model)
    out = np.full((len(qpos), 8, 3), np.nan)
    present = robot.key_present
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(robot.model, data)
        out[t, present] = robot.point_positions_w(data, robot.key_body_ids[present], robot.key_offsets_m[present])
    return out

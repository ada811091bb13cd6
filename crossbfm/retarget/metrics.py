"""Quality metrics of one retargeted clip (all JSON-ready floats, SI units)."""

from __future__ import annotations

import numpy as np

from crossbfm.rotations import vector_norm

FLOAT_DIGITS = 6
FLOATING_M = 0.01
PENETRATION_M = -0.01
LIMIT_SLACK_RAD = 1e-6
"""A joint beyond its range by more than this counts as a limit violation."""


def _r(x: float) -> float:
    return round(float(x), FLOAT_DIGITS)


def quality_metrics(
    *,
    key_pos_w: np.ndarray,
    key_target_w: np.ndarray,
    key_present: np.ndarray,
    joint_pos_rad: np.ndarray,
    joint_range_rad: np.ndarray,
    joint_limited: np.ndarray,
    lowest_z_m: np.ndarray,
    human_foot_contact: np.ndarray,
    self_contacts: np.ndarray,
    iterations: np.ndarray,
    ground_shift_m: np.ndarray,
    dt_s: float,
) -> dict[str, float | int]:
    """Metrics of a clip.

    Args:
        key_pos_w / key_target_w: ``(T, 8, 3)`` robot key bodies and their scaled human targets
            [m], both before the ground shift (the IK's own tracking error).
        key_present: ``(8,)`` which key bodies the robot has.
        joint_pos_rad: ``(T, n)``; ``joint_range_rad`` ``(n, 2)``; ``joint_limited`` ``(n,)``.
        lowest_z_m: ``(T,)`` lowest robot collision point after the ground shift.
        human_foot_contact: ``(T, 2)``; self_contacts ``(T,)``; iterations ``(T,)``.
        ground_shift_m: ``(T,)`` vertical shift the ground handling applied.
    """
    err = vector_norm(key_pos_w - key_target_w)[:, key_present]  # (T, k)
    names = ("knee", "foot", "elbow", "arm_tip")
    per_part = {}
    for i, part in enumerate(names):
        cols = [c for c, k in enumerate(np.flatnonzero(key_present)) if k % 4 == i]
        if cols:
            per_part[f"key_body_error_{part}_mean_m"] = _r(err[:, cols].mean())
    max_overshoot = _max_limit_overshoot_rad(joint_pos_rad, joint_range_rad, joint_limited)
    foot_speed = vector_norm(np.gradient(key_pos_w[:, [1, 5], :2], dt_s, axis=0))  # (T, 2)
    any_contact = human_foot_contact.any(axis=1)
    return {
        "frames": int(len(lowest_z_m)),
        "key_body_error_mean_m": _r(err.mean()),
        "key_body_error_max_m": _r(err.max()),
        **per_part,
        "joint_limit_violations": _limit_violations(joint_pos_rad, joint_range_rad, joint_limited) if max_overshoot > LIMIT_SLACK_RAD else 0,
        "joint_limit_max_overshoot_rad": _r(max(0.0, max_overshoot)),
        "foot_skating_m_s": _r(foot_speed[human_foot_contact].mean()) if human_foot_contact.any() else 0.0,
        "lowest_point_m": _r(lowest_z_m.min()),
        "penetration_frames_share": _r(np.mean(lowest_z_m < PENETRATION_M)),
        "floating_frames_share": _r(np.mean(any_contact & (lowest_z_m > FLOATING_M))),
        "self_contacts_per_frame": _r(self_contacts.mean()),
        "ik_iterations_mean": _r(iterations.mean()),
        "ik_iterations_max": int(iterations.max()),
        "ground_shift_mean_abs_m": _r(np.abs(ground_shift_m).mean()),
    }


def _max_limit_overshoot_rad(joint_pos_rad: np.ndarray, joint_range_rad: np.ndarray, joint_limited: np.ndarray) -> float:
    """Largest ``max(low - q, q - high)`` over frames and limited joints (``-inf`` with none), from
    each joint's extreme positions: a rounded difference is monotonic in ``q``, so this is the
    same number as the largest over every frame."""
    if not joint_limited.any() or not len(joint_pos_rad):
        return -np.inf
    below = joint_range_rad[joint_limited, 0] - joint_pos_rad[:, joint_limited].min(axis=0)
    above = joint_pos_rad[:, joint_limited].max(axis=0) - joint_range_rad[joint_limited, 1]
    return float(np.maximum(below, above).max())


def _limit_violations(joint_pos_rad: np.ndarray, joint_range_rad: np.ndarray, joint_limited: np.ndarray) -> int:
    """Frames times limited joints beyond their range by more than :data:`LIMIT_SLACK_RAD`."""
    q = joint_pos_rad[:, joint_limited]
    overshoot = np.maximum(joint_range_rad[joint_limited, 0] - q, q - joint_range_rad[joint_limited, 1])
    return int((overshoot > LIMIT_SLACK_RAD).sum())

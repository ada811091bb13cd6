"""quality_metrics: the joint-limit and key-body figures against their definitions, frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.retarget.metrics import LIMIT_SLACK_RAD, quality_metrics


def _clip(rng, num_frames=400, num_joints=12):
    key_pos = rng.normal(size=(num_frames, 8, 3))
    return dict(
        key_pos_w=key_pos,
        key_target_w=key_pos + rng.normal(scale=0.02, size=key_pos.shape),
        key_present=np.array([True, True, True, False, True, True, True, True]),
        joint_pos_rad=rng.uniform(-1.0, 1.0, size=(num_frames, num_joints)),
        joint_range_rad=np.tile([-1.2, 1.2], (num_joints, 1)),
        joint_limited=np.arange(num_joints) % 3 != 0,
        lowest_z_m=rng.normal(scale=0.01, size=num_frames),
        human_foot_contact=rng.random((num_frames, 2)) < 0.5,
        self_contacts=rng.integers(0, 3, num_frames),
        iterations=rng.integers(1, 5, num_frames),
        ground_shift_m=rng.normal(scale=0.01, size=num_frames),
        dt_s=1 / 30,
    )


def _limit_figures_frame_by_frame(clip):
    """Violations and largest overshoot, by the definition: every frame, every limited joint."""
    violations, largest = 0, 0.0
    for q in clip["joint_pos_rad"]:
        for j, (low, high) in enumerate(clip["joint_range_rad"]):
            if clip["joint_limited"][j]:
                overshoot = max(low - q[j], q[j] - high)
                violations += overshoot > LIMIT_SLACK_RAD
                largest = max(largest, overshoot)
    return violations, largest


@pytest.mark.parametrize("beyond", ["none", "limited", "unlimited only"])
def test_joint_limit_figures_follow_the_definition(beyond):
    rng = np.random.default_rng(3)
    clip = _clip(rng)
    q = clip["joint_pos_rad"]
    if beyond == "limited":
        q[17, 1] = 1.2 + 0.3  # joint 1 is limited: above its range
        q[200, 2] = -1.2 - 0.05  # joint 2: below
        q[201, 2] = -1.2 - 0.5 * LIMIT_SLACK_RAD  # beyond, but within the slack
    elif beyond == "unlimited only":
        q[5, 0] = q[6, 3] = 9.0  # joints 0 and 3 have no limits
    metrics = quality_metrics(**clip)
    violations, largest = _limit_figures_frame_by_frame(clip)
    assert metrics["joint_limit_violations"] == violations == {"none": 0, "limited": 2, "unlimited only": 0}[beyond]
    assert metrics["joint_limit_max_overshoot_rad"] == round(largest, 6)
    if beyond == "limited":
        assert metrics["joint_limit_max_overshoot_rad"] == 0.3


def test_key_body_errors_are_over_the_present_bodies():
    clip = _clip(np.random.default_rng(4))
    clip["key_pos_w"][:, 3] = np.nan  # the absent body has no position
    metrics = quality_metrics(**clip)
    error = np.linalg.norm(clip["key_pos_w"] - clip["key_target_w"], axis=-1)
    present = np.flatnonzero(clip["key_present"])
    assert metrics["key_body_error_mean_m"] == round(float(error[:, present].mean()), 6)
    assert metrics["key_body_error_max_m"] == round(float(error[:, present].max()), 6)
    assert metrics["key_body_error_foot_mean_m"] == round(float(error[:, [1, 5]].mean()), 6)
    assert metrics["key_body_error_arm_tip_mean_m"] == round(float(error[:, [7]].mean()), 6)  # body 3 is absent

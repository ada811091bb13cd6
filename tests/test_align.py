"""Canonical 163-d frames, quantile transport and the phase scan."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crossbfm.align.distributions import QUANTILE_LEVELS, quantile_transport, quantiles
from crossbfm.align.features import canonical_frames, slot_angles
from crossbfm.align.phase import phase_scan
from crossbfm.datasets import canonical as layout
from crossbfm.robots.config import JointSlot
from crossbfm.robots.slots import JOINT_SLOTS, SLOT_INDEX
from crossbfm.rotations import quat_from_axis_angle, quat_mul, quat_rotate

FPS = 30.0
Z = np.array([0.0, 0.0, 1.0])


def _walk(num_frames: int = 60, yaw: float = 0.0, offset=(0.0, 0.0)):
    """A root walking forward at 1.2 m/s with a slight roll sway, key bodies on a rigid frame."""
    t = np.arange(num_frames) / FPS
    heading = quat_from_axis_angle(Z, np.full(num_frames, yaw))
    sway = quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.1 * np.sin(2 * np.pi * t))
    root_quat_w = quat_mul(heading, sway)
    forward_w = quat_rotate(heading, np.array([1.0, 0.0, 0.0]))
    root_pos_w = np.array([*offset, 0.0]) + 1.2 * t[:, None] * forward_w + np.array([0.0, 0.0, 0.8])
    body_offsets_root = np.random.default_rng(0).normal(size=(8, 3)) * 0.3
    key_w = root_pos_w[:, None, :] + quat_rotate(root_quat_w[:, None, :].repeat(8, 1), body_offsets_root[None].repeat(num_frames, 0))
    return root_pos_w, root_quat_w, key_w


def _frames(root_pos_w, root_quat_w, key_w, scale_m=0.8):
    slots = np.tile(np.linspace(-1, 1, 33), (len(root_pos_w), 1))
    present = np.ones(33)
    present[31:] = 0.0  # no head
    key_present = np.ones(8)
    key_present[3] = 0.0
    return canonical_frames(
        root_pos_w=root_pos_w, root_quat_w=root_quat_w, key_body_pos_w=key_w, key_body_present=key_present,
        slot_pos=slots, slot_present=present, fps=FPS, scale_m=scale_m,
    )


def test_layout_covers_163_dims_without_overlap():
    slices = [layout.KEY_POS, layout.KEY_VEL, layout.KEY_MASK, layout.ROOT_HEIGHT, layout.ROOT_QUAT,
              layout.ROOT_LIN_VEL, layout.JOINT_POS, layout.JOINT_VEL, layout.JOINT_MASK]
    covered = np.concatenate([np.arange(163)[s] for s in slices])
    assert sorted(covered.tolist()) == list(range(layout.CANONICAL_DIM))


@settings(max_examples=25, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), dx=st.floats(-50, 50), dy=st.floats(-50, 50))
def test_frames_are_invariant_to_world_heading_and_position(yaw, dx, dy):
    reference = _frames(*_walk())
    moved = _frames(*_walk(yaw=yaw, offset=(dx, dy)))
    np.testing.assert_allclose(moved, reference, atol=2e-4)


def test_root_velocity_height_and_masks():
    frames = _frames(*_walk(), scale_m=0.8)
    np.testing.assert_allclose(frames[:, layout.ROOT_LIN_VEL][:, 0], 1.2 / 0.8, rtol=1e-4)
    np.testing.assert_allclose(frames[:, layout.ROOT_HEIGHT][:, 0], 1.0, rtol=1e-6)
    quat = frames[:, layout.ROOT_QUAT]
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-6)
    assert (quat[:, 0] >= 0).all() and np.abs(quat[:, 3]).max() < 1e-6  # no yaw left in the heading frame
    assert frames[:, layout.KEY_MASK].tolist()[0] == [1, 1, 1, 0, 1, 1, 1, 1]
    key = frames[:, layout.KEY_POS].reshape(-1, 8, 3)
    assert np.all(key[:, 3] == 0.0)  # absent body is zero
    assert np.all(frames[:, layout.JOINT_POS][:, 31:] == 0.0) and np.all(frames[:, layout.JOINT_MASK][:, 31:] == 0.0)
    # key-body velocity is the time derivative of the key-body block
    np.testing.assert_allclose(frames[1:-1, layout.KEY_VEL], (frames[2:, layout.KEY_POS] - frames[:-2, layout.KEY_POS]) * FPS / 2, atol=1e-4)


def test_slot_angles_apply_sign_and_offset():
    joint_pos = np.array([[0.5, -0.25], [0.1, 0.2]])
    mapping = [JointSlot("waist_yaw_joint", "waist_yaw", -1), JointSlot("l_sho", "left_shoulder_roll", 1, 0.3)]
    angles, present = slot_angles(joint_pos, ["l_sho", "waist_yaw_joint"], mapping)
    assert present.sum() == 2 and present[SLOT_INDEX["waist_yaw"]] == 1
    np.testing.assert_allclose(angles[:, SLOT_INDEX["waist_yaw"]], [0.25, -0.2])
    np.testing.assert_allclose(angles[:, SLOT_INDEX["left_shoulder_roll"]], [0.8, 0.4])
    assert angles.shape == (2, len(JOINT_SLOTS))


def test_quantile_transport_matches_ranks_between_robots():
    rng = np.random.default_rng(1)
    source = quantiles(rng.normal(1.0, 0.1, 20000))  # a tall robot's arm-tip heights
    target = quantiles(rng.normal(0.5, 0.05, 20000))  # a small robot's
    np.testing.assert_allclose(quantile_transport(1.0, source, target), 0.5, atol=0.01)
    np.testing.assert_allclose(quantile_transport(1.1, source, target), 0.55, atol=0.01)  # +1 sigma -> +1 sigma
    grid = np.linspace(0.5, 1.5, 50)
    assert np.all(np.diff(quantile_transport(grid, source, target)) >= 0)
    np.testing.assert_allclose(quantile_transport(np.array(source), source, source), source, atol=1e-9)
    assert len(source) == len(QUANTILE_LEVELS)


@pytest.mark.parametrize("delta", [-7, 0, 3, 12])
def test_phase_scan_recovers_a_shift_exactly(delta):
    rng = np.random.default_rng(2)
    base = np.cumsum(rng.normal(size=(400, 16)), axis=0)  # smooth-ish trajectory
    a = base[20:320]
    b = base[20 - delta : 320 - delta]  # b[t + delta] == a[t]
    best, cosine, scores = phase_scan(a, b, max_offset=15)
    assert best == delta
    assert cosine == pytest.approx(1.0, abs=1e-9)
    assert len(scores) == 31


def test_timeline_mismatch_is_refused_naming_clip_robot_and_frame(tmp_path):
    from crossbfm.errors import InputError
    from crossbfm.stages.align import _check_timeline

    human = np.arange(10, dtype=np.int64) * 33_333_333
    _check_timeline(human, human.copy(), "walk1_subject1", "t1", tmp_path / "motion.mcap")  # same timeline: fine
    with pytest.raises(InputError, match=r"clip 'walk1_subject1' robot 't1' has 9 frames but the human clip has 10"):
        _check_timeline(human, human[:9], "walk1_subject1", "t1", tmp_path / "motion.mcap")
    shifted = human.copy()
    shifted[4:] += 1
    with pytest.raises(InputError, match=r"frame 4 is at 133333333 ns but the human frame is at 133333332 ns \(6 frames differ\)"):
        _check_timeline(human, shifted, "walk1_subject1", "t1", tmp_path / "motion.mcap")

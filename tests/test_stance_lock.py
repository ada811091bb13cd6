"""The stance-foot lock (crossbfm.retarget.stance.lock_stance_feet), computed per contact run with
numpy, against the frame-by-frame rule it replaced: byte-identical targets on a real clip, on
contact patterns with the edge cases (contact on the first and last frame, touchdown during a
fade), and with the yaw hold off; and the kept standing-pose frames against a fresh MjData."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from crossbfm.datasets.bvh import load_bvh
from crossbfm.retarget.ground import GroundSettings, analyse_human_ground
from crossbfm.retarget.robot_poses import standing_frames
from crossbfm.retarget.stance import FOOT_PAIRS, contact_runs, lock_stance_feet, sole_front_point_b
from crossbfm.retarget.targets import TargetSettings, build_ik_targets
from crossbfm.robots import compile_robot


def frame_by_frame_lock(robot, pos_w, rot_w, foot_contact, release_frames):
    """The rule one frame at a time: hold yaw and contact point from touchdown, fade after lift-off."""
    pos_w, rot_w = pos_w.copy(), rot_w.copy()
    pairs = robot.config.ik_pairs
    humans = [p.human for p in pairs]
    data = mujoco.MjData(robot.model)
    data.qpos[:] = robot.standing_qpos
    mujoco.mj_kinematics(robot.model, data)

    def rot_z(angle):
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    for side, name in enumerate(FOOT_PAIRS):
        k = humans.index(name)
        body = int(robot.ik_body_ids[k])
        contact_b = sole_front_point_b(robot, body) - robot.ik_offsets_m[k]
        forward_b = data.xmat[body].reshape(3, 3).T @ np.array([1.0, 0.0, 0.0])
        turn = pairs[k].orientation_weight > 0
        yaw_fix, xy_fix, anchor = 0.0, np.zeros(2), None
        faded_from, since_lift_off = (0.0, np.zeros(2)), release_frames
        for t in range(len(pos_w)):
            rot, pos = rot_w[t, k], pos_w[t, k]
            forward = rot @ forward_b
            yaw = float(np.arctan2(forward[1], forward[0]))
            if foot_contact[t, side]:
                if anchor is None:
                    turned = rot_z(yaw_fix) @ rot if turn else rot
                    anchor = (yaw + yaw_fix, pos[:2] + xy_fix + (turned @ contact_b)[:2])
                if turn:
                    yaw_fix = float(np.angle(np.exp(1j * (anchor[0] - yaw))))
                turned = rot_z(yaw_fix) @ rot if turn else rot
                xy_fix = anchor[1] - pos[:2] - (turned @ contact_b)[:2]
            else:
                if anchor is not None:
                    anchor, faded_from, since_lift_off = None, (yaw_fix, xy_fix.copy()), 0
                since_lift_off += 1
                remaining = max(0.0, 1.0 - since_lift_off / release_frames)
                yaw_fix, xy_fix = faded_from[0] * remaining, faded_from[1] * remaining
            if turn:
                rot_w[t, k] = rot_z(yaw_fix) @ rot
            pos_w[t, k, :2] = pos[:2] + xy_fix
    return pos_w, rot_w


@pytest.fixture(scope="module")
def g1():
    return compile_robot("g1")


@pytest.fixture(scope="module")
def walk_targets(lafan_dir: Path, g1):
    """G1's targets on walk4 frames 0-400 before the lock, and the human's foot contacts."""
    human = load_bvh(lafan_dir / "walk4_subject1.bvh").slice_frames(0, 400)
    ground = analyse_human_ground(human, GroundSettings())
    free = build_ik_targets(human, g1, ground, TargetSettings(stance_foot_lock=False))
    return free, ground.foot_contact


def _assert_same(a, b):
    for new, reference in zip(a, b, strict=True):
        assert new.tobytes() == reference.tobytes(), np.abs(new - reference).max()


def test_the_lock_equals_the_frame_by_frame_rule_on_a_real_clip(g1, walk_targets):
    free, contact = walk_targets
    assert min(len(contact_runs(contact[:, side])) for side in range(2)) >= 4
    for release_frames in (6, 40):  # 40: touchdowns while the previous correction still fades
        new = lock_stance_feet(g1, free.pos_w, free.rot_w, contact, release_frames)
        _assert_same(new, frame_by_frame_lock(g1, free.pos_w, free.rot_w, contact, release_frames))
        assert not np.array_equal(new[0], free.pos_w)


def test_the_lock_equals_the_frame_by_frame_rule_at_the_clip_ends_and_without_yaw(g1, walk_targets):
    free, _ = walk_targets
    frames = len(free.pos_w)
    contact = np.zeros((frames, 2), dtype=bool)
    contact[:30, 0] = contact[35:90, 0] = contact[200:, 0] = True  # first frame, a 5-frame gap, last frame
    contact[10:11, 1] = contact[12:50, 1] = contact[300:301, 1] = True  # one-frame runs
    _assert_same(lock_stance_feet(g1, free.pos_w, free.rot_w, contact, 8), frame_by_frame_lock(g1, free.pos_w, free.rot_w, contact, 8))
    pairs = tuple(dataclasses.replace(p, orientation_weight=0.0) if p.human in FOOT_PAIRS else p for p in g1.config.ik_pairs)
    no_yaw = dataclasses.replace(g1, config=dataclasses.replace(g1.config, ik_pairs=pairs))
    locked = lock_stance_feet(no_yaw, free.pos_w, free.rot_w, contact, 8)
    _assert_same(locked, frame_by_frame_lock(no_yaw, free.pos_w, free.rot_w, contact, 8))
    np.testing.assert_array_equal(locked[1], free.rot_w)


def test_contact_runs():
    contact = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1], dtype=bool)
    np.testing.assert_array_equal(contact_runs(contact), [[0, 2], [4, 5], [6, 9]])
    assert contact_runs(np.zeros(4, dtype=bool)).shape == (0, 2)


def test_standing_frames_are_a_fresh_kinematics_and_read_only(g1):
    data = mujoco.MjData(g1.model)
    data.qpos[:] = g1.standing_qpos
    mujoco.mj_kinematics(g1.model, data)
    frames = standing_frames(g1)
    assert standing_frames(g1) is frames
    for name in ("xpos", "xmat", "geom_xpos", "geom_xmat"):
        np.testing.assert_array_equal(getattr(frames, name), getattr(data, name))
        with pytest.raises(ValueError):
            getattr(frames, name)[0, 0] = 1.0

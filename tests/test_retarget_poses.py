"""The retargeter's post-IK pass (crossbfm.retarget.poses, and the motion's finite-difference
velocities) against the frame-by-frame computation it replaced: same poses, same self-contacts,
same metrics, same velocity bits, on a real clip where the robot touches itself."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from crossbfm.datasets.bvh import load_bvh
from crossbfm.retarget import poses as post_ik
from crossbfm.retarget.poses import bounding_volume_marks_off, clip_poses, measure_frames
from crossbfm.retarget.retargeter import finite_difference_qvel, retarget_clip
from crossbfm.retarget.slip import FootGeoms, FootTrack, robot_foot_slip_m_s
from crossbfm.robots import compile_robot


def per_frame_reference(robot, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """The pass as it was: kinematics, collision (viewer marks on) and key points frame by frame."""
    model = robot.model
    data = mujoco.MjData(model)
    present = robot.key_present
    out = {
        "geom_xpos": np.empty((len(qpos), model.ngeom, 3)),
        "geom_xmat": np.empty((len(qpos), model.ngeom, 9)),
        "body_xpos": np.empty((len(qpos), model.nbody, 3)),
        "key_pos": np.full((len(qpos), 8, 3), np.nan),
        "self_contacts": np.empty(len(qpos), dtype=np.int64),
    }
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        out["self_contacts"][t] = data.ncon
        out["geom_xpos"][t], out["geom_xmat"][t], out["body_xpos"][t] = data.geom_xpos, data.geom_xmat, data.xpos
        out["key_pos"][t, present] = robot.point_positions_w(data, robot.key_body_ids[present], robot.key_offsets_m[present])
    return out


@pytest.fixture(scope="module")
def getting_up(lafan_dir: Path):
    """G1 on frames 150-230 of fallAndGetUp1 (the hands meet the legs and trunk from frame ~170)."""
    robot = compile_robot("g1")
    human = load_bvh(lafan_dir / "fallAndGetUp1_subject1.bvh").slice_frames(150, 230)
    return robot, human, retarget_clip(human, robot, backend="mink")


def test_post_ik_pass_matches_the_per_frame_computation(getting_up):
    robot, human, result = getting_up
    qpos = result.motion.qpos
    reference = per_frame_reference(robot, qpos)
    assert reference["self_contacts"].sum() > 0, "the clip must make the robot touch itself for this test to mean anything"
    poses = clip_poses(robot, qpos)
    np.testing.assert_array_equal(poses.self_contacts, reference["self_contacts"])
    # on the measuring model: the collision geoms, each with the full model's pose
    geoms = robot.measuring.geom_ids
    assert len(geoms) < robot.model.ngeom
    np.testing.assert_array_equal(poses.geom_xpos, reference["geom_xpos"][:, geoms])
    np.testing.assert_array_equal(poses.geom_xmat, reference["geom_xmat"][:, geoms])
    np.testing.assert_array_equal(poses.body_xpos, reference["body_xpos"])
    present = robot.key_present
    key = poses.points_w(robot.key_body_ids[present], robot.key_offsets_m[present])
    np.testing.assert_allclose(key, reference["key_pos"][:, present], rtol=0, atol=1e-12)
    # the retargeter's metrics are the reference computation's
    assert result.metrics["self_contacts_per_frame"] == round(float(reference["self_contacts"].mean()), 6)
    np.testing.assert_allclose(result.motion.key_body_pos_w[:, present], reference["key_pos"][:, present], atol=1e-12)
    feet = [int(b) for b in robot.key_body_ids[[1, 5]]]
    on_floor = np.zeros(len(qpos))  # the output motion stands on the floor
    slip = robot_foot_slip_m_s(robot.measuring.collision, poses.geom_xpos, poses.geom_xmat, poses.body_xpos, feet, on_floor, human.dt_s)
    assert slip == robot_foot_slip_m_s(
        robot.collision, reference["geom_xpos"], reference["geom_xmat"], reference["body_xpos"], feet, on_floor, human.dt_s
    )
    assert result.timings_s["post_ik_cpu_s"] > 0


@pytest.mark.parametrize("block_frames", [7, 79, 256])
def test_measures_block_by_block_are_the_measures_of_the_whole_clips_poses(getting_up, monkeypatch, block_frames):
    """80 frames in blocks of 7 (the last of 3 frames), of 79 (the last of one) and in one block."""
    robot, _, result = getting_up
    qpos = result.motion.qpos
    monkeypatch.setattr(post_ik, "BLOCK_FRAMES", block_frames)
    present = robot.key_present
    feet = [int(b) for b in robot.key_body_ids[[1, 5]]]
    measured = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    poses = clip_poses(robot, qpos)
    assert poses.self_contacts.sum() > 0
    np.testing.assert_array_equal(measured.self_contacts, poses.self_contacts)
    assert measured.points_w.tobytes() == poses.points_w(robot.key_body_ids[present], robot.key_offsets_m[present]).tobytes()
    geometry = robot.measuring.collision
    assert measured.lowest_z_m.tobytes() == geometry.lowest_point_z(poses.geom_xpos, poses.geom_xmat).tobytes()
    assert len(measured.feet) == 2
    for body, foot in zip(feet, measured.feet, strict=True):
        whole = FootTrack.of(FootGeoms.of(geometry, body), poses.geom_xpos, poses.geom_xmat, poses.body_xpos)
        for name in ("origin_xy_m", "lowest_now_w", "lowest_later_w"):
            assert getattr(foot, name).tobytes() == getattr(whole, name).tobytes(), name


def test_the_pass_on_mujocos_own_kinematics_gives_the_same_bits(getting_up, monkeypatch):
    """Where the compiled kinematics is refused, ``mj_kinematics`` places the frames: the same measures."""
    robot, _, result = getting_up
    qpos = result.motion.qpos
    present = robot.key_present
    feet = [int(b) for b in robot.key_body_ids[[1, 5]]]
    assert robot.measuring.kinematics is not None
    compiled = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    monkeypatch.setitem(robot.measuring.__dict__, "kinematics", None)
    own = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    for name in ("points_w", "lowest_z_m", "self_contacts"):
        assert getattr(own, name).tobytes() == getattr(compiled, name).tobytes(), name
    for ours, theirs in zip(own.feet, compiled.feet, strict=True):
        for name in ("origin_xy_m", "lowest_now_w", "lowest_later_w"):
            assert getattr(ours, name).tobytes() == getattr(theirs, name).tobytes(), name


def test_one_mjdata_per_user_is_kept_and_what_it_held_changes_nothing(getting_up):
    robot, _, result = getting_up
    qpos = result.motion.qpos
    with post_ik.measuring_data(robot) as first:
        pass
    with post_ik.measuring_data(robot) as again, post_ik.measuring_data(robot) as other:
        assert again is first and other is not first
    present = robot.key_present
    feet = [int(b) for b in robot.key_body_ids[[1, 5]]]
    before = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    clip_poses(robot, qpos[::-1].copy())  # other frames, other contacts, on the same kept data
    after = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    assert after.self_contacts.sum() > 0
    for name in ("points_w", "lowest_z_m", "self_contacts"):
        assert getattr(after, name).tobytes() == getattr(before, name).tobytes(), name


def test_viewer_marks_are_restored_and_change_no_contact(getting_up):
    robot, _, result = getting_up
    model = robot.model
    marks = model.vis.global_.bvactive
    data = mujoco.MjData(model)
    counts = []
    for q in result.motion.qpos[-30:]:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        with bounding_volume_marks_off(model):
            mujoco.mj_collision(model, data)
            off = data.ncon
        mujoco.mj_collision(model, data)
        counts.append((off, data.ncon))
    assert model.vis.global_.bvactive == marks
    off, on = np.array(counts).T
    np.testing.assert_array_equal(off, on)


def per_frame_qvel(model, qpos: np.ndarray, dt_s: float) -> np.ndarray:
    """Central differences frame by frame with ``mj_differentiatePos`` (one-sided at the ends)."""
    qvel = np.zeros((len(qpos), model.nv))
    for t in range(len(qpos)):
        before, after = max(t - 1, 0), min(t + 1, len(qpos) - 1)
        mujoco.mj_differentiatePos(model, qvel[t], (after - before) * dt_s, qpos[before], qpos[after])
    return qvel


def test_motion_velocities_are_mujocos_bits(getting_up):
    robot, human, result = getting_up
    qpos = result.motion.qpos
    np.testing.assert_array_equal(result.motion.qvel, per_frame_qvel(robot.model, qpos, human.dt_s))
    assert np.abs(result.motion.qvel[:, 3:6]).max() > 0.5, "the trunk must turn for the quaternion part to be tested"


JOINTS_XML = """<mujoco><worldbody>
  <body><freejoint/><geom size="0.1"/>
    <body><joint type="ball"/><geom size="0.1"/>
      <body><joint type="hinge"/><joint type="slide"/><geom size="0.1"/></body></body></body>
</worldbody></mujoco>"""


def test_velocities_of_every_joint_kind_are_mujocos_bits():
    """Free, ball, hinge and slide joints on random configurations, with frames repeated (a null
    rotation: MuJoCo's x axis) and quaternions flipped (the same rotation, angle 2 pi folded to 0)."""
    model = mujoco.MjModel.from_xml_string(JOINTS_XML)
    rng = np.random.default_rng(3)
    qpos = rng.normal(size=(400, model.nq))
    for start in (3, 7):  # the free and the ball joint's quaternions
        quat = qpos[:, start : start + 4]
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        quat[1::5] = quat[0::5][: len(quat[1::5])]  # repeated orientation
        quat[2::5] = -quat[1::5][: len(quat[2::5])]  # the same orientation, flipped sign
        quat[3::5] = quat[2::5][: len(quat[3::5])] + 1e-9  # within a nanoradian
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    for dt_s in (1 / 30, 0.01):
        np.testing.assert_array_equal(finite_difference_qvel(model, qpos, dt_s), per_frame_qvel(model, qpos, dt_s))
    assert finite_difference_qvel(model, qpos[:1], 0.01).shape == (1, model.nv)

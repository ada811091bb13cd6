"""The compiled kinematics (crossbfm.robots.compiled_kinematics): MuJoCo's body and geom poses bit
for bit, on every shipped robot and on a model with every joint kind and frame shortcut, and
refused (``None``, the callers then run ``mj_kinematics``) where they would not be."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import crossbfm.robots.mujoco_frames as mujoco_frames
from crossbfm.robots import compile_robot
from crossbfm.robots.compiled_kinematics import POSE_FIELDS, KinematicTree, random_configurations
from crossbfm.robots.resolve import ROBOT_PATH_ENV


def assert_mujocos_bits(model, qpos: np.ndarray) -> None:
    tree = KinematicTree.of_model(model)
    assert tree is not None
    expected = mujoco_frames.kinematics_frames(model, mujoco.MjData(model), qpos, POSE_FIELDS)
    for name, ours in zip(POSE_FIELDS, tree.poses(qpos), strict=True):
        assert ours.tobytes() == expected[name].tobytes(), name


@pytest.mark.parametrize("name", ["g1", "t1", "h1", "op3", "berkeley_humanoid", "apollo", "n1"])
def test_every_robots_poses_are_mujocos_bits(name, request, monkeypatch):
    if name == "n1":  # its model is in the shared data
        monkeypatch.setenv(ROBOT_PATH_ENV, str(request.getfixturevalue("shared") / "menagerie"))
    robot = compile_robot(name)
    for model in (robot.model, robot.measuring.model):
        assert_mujocos_bits(model, random_configurations(model, np.random.default_rng(7), 300))


EVERY_KIND_XML = """<mujoco>
  <worldbody>
    <body name="base" pos="0.1 0.2 1" quat="0.9 0.1 0.3 0.2">
      <freejoint/>
      <geom name="at_the_body" type="box" size="0.1 0.1 0.1"/>
      <geom name="shifted" type="sphere" size="0.05" pos="0.1 0 0"/>
      <geom name="shifted_and_turned" type="capsule" size="0.02 0.1" pos="0.1 0.2 0.3" euler="10 20 30"/>
      <body name="shoulder" pos="0 0 -0.3" euler="5 -10 15">
        <joint name="ball" type="ball" pos="0 0 0.05"/>
        <geom type="ellipsoid" size="0.03 0.04 0.05" pos="0 0.01 -0.1"/>
        <body name="slider" pos="0.2 0 0" euler="0 30 0">
          <joint name="slide" type="slide" axis="1 1 0" ref="0.1" range="-0.2 0.3"/>
          <joint name="twist" type="hinge" axis="0 0.6 0.8" pos="0.01 0.02 0" ref="0.3" range="-1 2"/>
          <geom name="carries_the_mass" type="box" size="0.05 0.02 0.01" mass="1" pos="0.05 0.02 0" euler="20 30 40"/>
          <geom name="turned_as_the_inertia" type="cylinder" size="0.01 0.02" mass="0" euler="20 30 40"/>
        </body>
      </body>
      <body name="welded" pos="0 0.3 0">
        <geom type="sphere" size="0.02" pos="0.01 0 0"/>
      </body>
    </body>
    <body name="second_root" pos="1 0 0">
      <joint type="hinge" axis="1 0 0"/>
      <geom type="box" size="0.1 0.2 0.3" pos="0 0 0.1"/>
    </body>
  </worldbody>
</mujoco>"""
"""Free, ball, slide and hinge joints (two on one body, off the body origin, with reference
values), a welded body, a second tree, and geoms on every frame shortcut: at the body, shifted,
turned, at the body's inertial frame (the geom its mass comes from) and turned as it is."""


def test_every_joint_kind_and_frame_shortcut_gives_mujocos_bits():
    model = mujoco.MjModel.from_xml_string(EVERY_KIND_XML)
    assert set(model.jnt_type) == {int(kind) for kind in mujoco.mjtJoint.__members__.values()}
    assert set(model.geom_sameframe) == {int(same) for same in mujoco.mjtSameFrame.__members__.values()}
    assert np.count_nonzero(model.qpos0[model.jnt_qposadr[model.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE)]]) == 2
    assert_mujocos_bits(model, random_configurations(model, np.random.default_rng(3), 500))


def test_mocap_bodies_are_left_to_mujoco():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body mocap="true" pos="0 0 1"><geom size="0.1"/></body></worldbody></mujoco>'
    )
    assert KinematicTree.of_model(model) is None


def test_a_single_differing_bit_leaves_the_model_to_mujoco(monkeypatch):
    model = mujoco.MjModel.from_xml_string(EVERY_KIND_XML)
    assert KinematicTree.of_model(model) is not None
    own = mujoco_frames.kinematics_frames

    def one_bit_off(*args, **kwargs):
        poses = own(*args, **kwargs)
        poses["geom_xpos"][5, 3, 1] = np.nextafter(poses["geom_xpos"][5, 3, 1], np.inf)
        return poses

    monkeypatch.setattr(mujoco_frames, "kinematics_frames", one_bit_off)
    assert KinematicTree.of_model(model) is None


def test_random_configurations_cover_each_joints_range():
    model = mujoco.MjModel.from_xml_string(EVERY_KIND_XML)
    qpos = random_configurations(model, np.random.default_rng(0), 400)
    np.testing.assert_array_equal(qpos[0], model.qpos0)
    for joint in np.flatnonzero(model.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE)):
        values = qpos[1:, model.jnt_qposadr[joint]]
        low, high = model.jnt_range[joint] if model.jnt_limited[joint] else (-np.pi, np.pi)
        assert low <= values.min() < low + 0.1 * (high - low) and high - 0.1 * (high - low) < values.max() <= high
        assert 0.15 < np.mean(values == model.qpos0[model.jnt_qposadr[joint]]) < 0.35
    free_quat = qpos[1:, 3:7]
    assert np.ptp(np.linalg.norm(free_quat, axis=1)) > 1.0, (
        "quaternions of other lengths than one exercise the normalisation"
    )

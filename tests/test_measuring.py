"""The measuring model (crossbfm.robots.measuring): the robot without the geoms its measures do not
read, placing every body, site and kept geom as the full model does, bit for bit, with the same
self-contacts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from crossbfm.retarget.poses import bounding_volume_marks_off
from crossbfm.robots import compile_robot
from crossbfm.robots.compiled_kinematics import random_configurations
from crossbfm.robots.geometry import CollisionGeometry
from crossbfm.robots.measuring import without_unmeasured_geoms
from crossbfm.robots.mujoco_frames import kinematics_frames
from crossbfm.robots.resolve import ROBOT_PATH_ENV
from crossbfm.robots.separation import collidable_pairs

FIELDS = ("xpos", "xmat", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat")


def contacts(model, qpos: np.ndarray) -> list[list[tuple[int, int]]]:
    """Each frame's contacts of ``mj_collision`` as (body, body) pairs, in MuJoCo's order."""
    data = mujoco.MjData(model)
    frames = []
    with bounding_volume_marks_off(model):
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            frames.append([tuple(model.geom_bodyid[data.contact.geom[i]]) for i in range(data.ncon)])
    return frames


def assert_places_as_the_full_model(full, measuring, qpos: np.ndarray) -> None:
    whole = kinematics_frames(full, mujoco.MjData(full), qpos, FIELDS)
    kept = kinematics_frames(measuring.model, mujoco.MjData(measuring.model), qpos, FIELDS)
    for name in FIELDS:
        expected = whole[name][:, measuring.geom_ids] if name.startswith("geom") else whole[name]
        assert kept[name].tobytes() == expected.tobytes(), name


ROBOTS = ["g1", "t1", "h1", "op3", "berkeley_humanoid", "apollo", "n1"]


@pytest.mark.parametrize("name", ROBOTS)
def test_the_measuring_model_places_and_collides_as_the_robots_own(name, request, monkeypatch):
    if name == "n1":  # its model is in the shared data
        monkeypatch.setenv(ROBOT_PATH_ENV, str(request.getfixturevalue("shared") / "menagerie"))
    robot = compile_robot(name)
    measuring = robot.measuring
    model = robot.model
    visual_only = ((model.geom_contype == 0) & (model.geom_conaffinity == 0)) & ~np.isin(
        np.arange(model.ngeom), robot.collision.geom_ids
    )
    np.testing.assert_array_equal(measuring.geom_ids, np.flatnonzero(~visual_only))
    assert measuring.model.ngeom < model.ngeom, "every shipped robot has visual geoms to leave out"
    np.testing.assert_array_equal(measuring.geom_ids[measuring.collision.geom_ids], robot.collision.geom_ids)
    qpos = random_configurations(model, np.random.default_rng(len(name)), 200)
    assert_places_as_the_full_model(model, measuring, qpos)
    expected = contacts(model, qpos)
    if len(collidable_pairs(model)):  # not Apollo: MuJoCo's filters pair none of its geoms
        assert any(expected), "random configurations must put the robot in self-contact for this test to mean anything"
    assert contacts(measuring.model, qpos) == expected


ODD_XML = """<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="trunk" pos="0 0 1">
      <freejoint/>
      <body name="arm" pos="0.2 0 0">
        <joint type="hinge" axis="0 1 0"/>
        <geom name="arm_collision" type="capsule" fromto="0 0 0 0.3 0 0" size="0.04"/>
        <geom name="arm_visual" type="box" size="0.15 0.05 0.05" pos="0.15 0 0" contype="0" conaffinity="0" group="1"/>
        <body name="hand" pos="0.3 0 0">
          <joint type="hinge" axis="0 0 1"/>
          <geom name="hand_visual" type="sphere" size="0.05" contype="0" conaffinity="0" group="2"/>
        </body>
      </body>
      <frame pos="0 0.1 0">
        <geom name="trunk_visual_in_frame" type="sphere" size="0.1" contype="0" conaffinity="0" group="1"/>
      </frame>
      <geom name="trunk_collision" type="box" size="0.1 0.1 0.2"/>
      <body name="light" pos="-0.2 0 0">
        <joint type="hinge" axis="1 0 0"/>
        <geom name="light_collision" type="sphere" size="0.03" density="0"/>
        <geom name="light_visual" type="sphere" size="0.06" contype="0" conaffinity="0" group="1"/>
        <geom name="light_hidden" type="sphere" size="0.06" contype="0" conaffinity="0" group="4"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""
"""Geoms written after a child body and inside a frame (MuJoCo numbers them body by body), a body
with visual geoms alone (they stand in for its collision geometry and stay), and a body whose whole
mass is in a visual geom (left out, it would leave the body massless)."""


def test_an_odd_model_keeps_its_collision_geoms_and_their_poses():
    model = mujoco.MjModel.from_xml_string(ODD_XML)
    measuring = without_unmeasured_geoms(
        mujoco.MjSpec.from_string(ODD_XML), model, CollisionGeometry(model), "odd model"
    )
    names = [measuring.model.geom(g).name for g in range(measuring.model.ngeom)]
    assert names == ["floor", "trunk_collision", "arm_collision", "hand_visual", "light_collision"]
    np.testing.assert_array_equal(measuring.geom_ids, [model.geom(n).id for n in names])
    qpos = random_configurations(model, np.random.default_rng(1), 100)
    assert_places_as_the_full_model(model, measuring, qpos)
    assert contacts(measuring.model, qpos) == contacts(model, qpos)


def test_a_spec_that_is_not_the_models_is_refused():
    model = mujoco.MjModel.from_xml_string(ODD_XML)
    moved = ODD_XML.replace('<body name="light" pos="-0.2 0 0">', '<body name="light" pos="-0.25 0 0">')
    with pytest.raises(RuntimeError, match="odd model: its measuring model does not match its model"):
        without_unmeasured_geoms(mujoco.MjSpec.from_string(moved), model, CollisionGeometry(model), "odd model")

"""Foot slip metrics on inline MJCF feet with known motions: sliding, rolling, lifting."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from crossbfm.retarget.slip import (
    has_collision_geometry,
    human_foot_slip_m_s,
    human_toe_slip_m_s,
    lowest_material_points_w,
    robot_foot_slip_m_s,
)
from crossbfm.robots.geometry import CollisionGeometry

DT_S = 1.0 / 30.0
FOOT_XML = """
<mujoco>
  <worldbody>
    <body name="foot">
      <freejoint/>
      {geom}
    </body>
  </worldbody>
</mujoco>
"""


def _model(geom: str):
    return mujoco.MjModel.from_xml_string(FOOT_XML.format(geom=geom))


def _frames(model, poses: list[tuple[np.ndarray, np.ndarray]]):
    """geom_xpos, geom_xmat, body xpos for foot poses (position, quat wxyz)."""
    data = mujoco.MjData(model)
    out = [np.empty((len(poses), model.ngeom, 3)), np.empty((len(poses), model.ngeom, 9)), np.empty((len(poses), model.nbody, 3))]
    for t, (pos, quat) in enumerate(poses):
        data.qpos[:3], data.qpos[3:7] = pos, quat
        mujoco.mj_kinematics(model, data)
        out[0][t], out[1][t], out[2][t] = data.geom_xpos, data.geom_xmat, data.xpos
    return out


def _slip(model, poses):
    geom_xpos, geom_xmat, body_xpos = _frames(model, poses)
    return robot_foot_slip_m_s(CollisionGeometry(model), geom_xpos, geom_xmat, body_xpos, [1], np.zeros(len(poses)), DT_S)


def _about_y(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad / 2), 0.0, np.sin(angle_rad / 2), 0.0])


def test_a_sliding_box_slips_at_its_speed():
    model = _model('<geom type="box" size="0.1 0.05 0.02"/>')
    speed = 0.5
    poses = [(np.array([speed * DT_S * t, 0.0, 0.02]), np.array([1.0, 0, 0, 0])) for t in range(10)]
    slip = _slip(model, poses)
    assert slip["foot_slip_contact_point_m_s"] == pytest.approx(speed)
    assert slip["foot_slip_body_origin_m_s"] == pytest.approx(speed)


@pytest.mark.parametrize("geom", [
    '<geom type="sphere" size="0.05"/>',
    '<geom type="ellipsoid" size="0.05 0.05 0.05"/>',
    '<geom type="capsule" size="0.05 0.03" euler="90 0 0"/>',
])
def test_rolling_without_sliding_is_no_contact_point_slip(geom):
    """A ball (or a capsule lying across the direction of travel) rolling on the floor: the
    material point under it is at rest, while its centre moves at radius x spin."""
    model = _model(geom)
    radius, spin = 0.05, 6.0  # [m], [rad/s]
    poses = [(np.array([radius * spin * DT_S * t, 0.0, radius]), _about_y(spin * DT_S * t)) for t in range(12)]
    slip = _slip(model, poses)
    assert slip["foot_slip_body_origin_m_s"] == pytest.approx(radius * spin)
    # one frame turns the ball by 0.2 rad: the bottom point moves by r (angle - sin angle), second order
    assert slip["foot_slip_contact_point_m_s"] < 0.05 * radius * spin


def test_a_heel_lifting_about_the_toe_edge_does_not_slip():
    """A box foot pivoting about its front bottom edge (heel-off): the edge stays put, the origin moves."""
    model = _model('<geom type="box" size="0.1 0.05 0.02" pos="0 0 0"/>')
    edge_b = np.array([0.1, 0.0, -0.02])
    poses = []
    for t in range(1, 11):  # from a tilted start: on a flat box the lowest point is the sole's centre
        quat = _about_y(0.04 * t)  # the toe end turns down about the edge: the heel lifts
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        poses.append((np.array([0.3, 0.0, 0.0]) - rot.reshape(3, 3) @ edge_b, quat))
    geom_xpos, geom_xmat, _ = _frames(model, poses)
    now, _ = lowest_material_points_w(CollisionGeometry(model), geom_xpos, geom_xmat, 1)
    np.testing.assert_allclose(now, [[0.3, 0.0, 0.0]] * 10, atol=1e-12)  # the edge is the lowest point
    slip = _slip(model, poses)
    assert slip["foot_slip_body_origin_m_s"] > 0.005  # the origin swings about the edge
    assert slip["foot_slip_contact_point_m_s"] < 1e-9


def test_a_lifted_foot_is_not_counted_and_the_same_point_is_followed():
    model = _model('<geom type="box" size="0.1 0.05 0.02"/>')
    poses = [(np.array([0.1 * t, 0.0, 0.02 + (0.05 if t >= 5 else 0.0)]), np.array([1.0, 0, 0, 0])) for t in range(10)]
    geom_xpos, geom_xmat, body_xpos = _frames(model, poses)
    now, later = lowest_material_points_w(CollisionGeometry(model), geom_xpos, geom_xmat, 1)
    assert np.allclose(now[:, 2], [0.0] * 5 + [0.05] * 5)
    np.testing.assert_allclose(later[:, 0] - now[:-1, 0], 0.1)  # a rigid translation moves every point alike
    slip = _slip(model, poses)
    assert slip["foot_slip_contact_point_m_s"] == pytest.approx(0.1 / DT_S)  # frames 0-4 only, then too high
    lifted = robot_foot_slip_m_s(CollisionGeometry(model), geom_xpos, geom_xmat, body_xpos, [1], np.full(10, 0.05), DT_S)
    assert lifted["foot_slip_contact_point_m_s"] == 0.0 and lifted["foot_slip_body_origin_m_s"] == 0.0


def test_human_toe_slip_counts_frames_near_the_floor():
    toe = np.zeros((6, 2, 3))
    toe[:, 0, 0] = 0.01 * np.arange(6)  # left toe creeps 1 cm per frame on the floor
    toe[:, 1, 0] = 0.3 * np.arange(6)  # right toe swings fast, 10 cm up
    toe[:, 1, 2] = 0.1
    assert human_toe_slip_m_s(toe, 0.0, DT_S) == pytest.approx(0.01 / DT_S)


def test_human_foot_slip_follows_the_lowest_of_toe_and_heel():
    num_frames = 8
    feet = np.zeros((num_frames, 2, 2, 3))  # (T, side, [toe, heel], xyz)
    feet[:, :, 1, 0] = -0.2  # heels 20 cm behind the toes
    # left: toe 5 cm up, heel sliding back 1 cm per frame on the floor (a heel skim)
    feet[:, 0, 0, 2] = 0.05
    feet[:, 0, 1, 0] -= 0.01 * np.arange(num_frames)
    # right: toe still on the floor while the heel rises (a roll onto the toe): no slip
    feet[:, 1, 1, 2] = 0.01 * np.arange(num_frames)
    assert human_foot_slip_m_s(feet, 0.0, DT_S) == pytest.approx(0.5 * 0.01 / DT_S)
    # the toe alone sees nothing on the left foot: the robot's rule counts the heel too
    assert human_toe_slip_m_s(feet[:, :, 0], 0.0, DT_S) == 0.0
    # the point that was lowest is followed: the step where the left heel lifts 3 cm is not counted
    feet[4:, 0, 1, 2] = 0.03
    assert human_foot_slip_m_s(feet, 0.0, DT_S) == pytest.approx(0.01 / DT_S * 3 / 10)  # 3 left steps of 7, 7 right


def test_each_shapes_lowest_point_is_on_the_floor_at_its_distance_and_followed_as_the_same_point(tumbling_shapes):
    """Tumbling shapes (each primitive, a mesh, a two-geom foot): the lowest point lies at MuJoCo's
    distance from the floor, and one frame later it is the same point of the geometry."""
    shapes = tumbling_shapes
    model, geom_xpos, geom_xmat = shapes.model, shapes.geom_xpos, shapes.geom_xmat
    geometry = CollisionGeometry(model)
    frames = len(geom_xpos)
    for body in range(1, model.nbody):
        now, later = lowest_material_points_w(geometry, geom_xpos, geom_xmat, body)
        np.testing.assert_allclose(now[:, 2], shapes.floor_distance_m[:, body - 1], rtol=0, atol=1e-6, err_msg=f"body {body}")
        # the point followed to t + 1 is the same point of the geom that holds it at t
        geoms = np.arange(model.body_geomadr[body], model.body_geomadr[body] + model.body_geomnum[body])
        rot = geom_xmat.reshape(frames, -1, 3, 3)
        local_now = np.einsum("tgji,tgj->tgi", rot[:-1, geoms], now[:-1, None] - geom_xpos[:-1, geoms])
        local_later = np.einsum("tgji,tgj->tgi", rot[1:, geoms], later[:, None] - geom_xpos[1:, geoms])
        holder = np.argmin(np.abs(np.linalg.norm(local_now - local_later, axis=-1)), axis=1)
        np.testing.assert_allclose(local_later[np.arange(frames - 1), holder], local_now[np.arange(frames - 1), holder], atol=1e-12)


def test_a_foot_whose_only_geom_is_a_height_field_has_no_lowest_point_and_is_left_out():
    xml = """<mujoco><asset><hfield name="pad" nrow="3" ncol="3" size="0.1 0.1 0.02 0.01"/></asset>
      <worldbody>
        <body name="pad_foot"><freejoint/><geom type="hfield" hfield="pad"/></body>
        <body name="box_foot" pos="1 0 0"><freejoint/><geom type="box" size="0.1 0.05 0.02"/></body>
      </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    geometry = CollisionGeometry(model)
    assert not has_collision_geometry(geometry, 1) and has_collision_geometry(geometry, 2)
    with pytest.raises(ValueError, match="no collision geom with a lowest point"):
        lowest_material_points_w(geometry, np.zeros((2, model.ngeom, 3)), np.tile(np.eye(3).ravel(), (2, model.ngeom, 1)), 1)
    # both feet asked for: the height-field foot is left out, the box foot still slides at its speed
    data = mujoco.MjData(model)
    speed, frames = 0.5, 10
    geom_xpos, geom_xmat, body_xpos = np.empty((frames, model.ngeom, 3)), np.empty((frames, model.ngeom, 9)), np.empty((frames, model.nbody, 3))
    for t in range(frames):
        data.qpos[:] = [0, 0, 0.3, 1, 0, 0, 0, 1 + speed * DT_S * t, 0, 0.02, 1, 0, 0, 0]
        mujoco.mj_kinematics(model, data)
        geom_xpos[t], geom_xmat[t], body_xpos[t] = data.geom_xpos, data.geom_xmat, data.xpos
    slip = robot_foot_slip_m_s(geometry, geom_xpos, geom_xmat, body_xpos, [1, 2], np.zeros(frames), DT_S)
    assert slip["foot_slip_contact_point_m_s"] == pytest.approx(speed)

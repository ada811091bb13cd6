"""The separating-plane self-contact screen (crossbfm.robots.separation): its support functions are
the shapes' own, it only ever proves frames that ``mj_collision`` finds free, and it proves most of them."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from crossbfm.datasets.bvh import load_bvh
from crossbfm.retarget.poses import bounding_volume_marks_off, clip_poses
from crossbfm.retarget.retargeter import retarget_clip
from crossbfm.robots import compile_robot
from crossbfm.robots.mujoco_frames import kinematics_frames
from crossbfm.robots.separation import (
    _HULL,
    TOLERANCE_M,
    SeparationScreen,
    _cube_cell,
    _cube_cell_centres,
    _support,
    collidable_pairs,
)

PYPI_ROBOTS = ["g1", "t1", "h1", "op3", "berkeley_humanoid"]


def mujoco_contacts(model, qpos: np.ndarray) -> np.ndarray:
    """``(T,)`` ``ncon`` of ``mj_collision`` after ``mj_kinematics``, frame by frame."""
    data = mujoco.MjData(model)
    counts = np.empty(len(qpos), np.int64)
    with bounding_volume_marks_off(model):
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            counts[t] = data.ncon
    return counts


def geom_poses(model, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``geom_xpos`` ``(T, ngeom, 3)`` and ``geom_xmat`` ``(T, ngeom, 9)`` after ``mj_kinematics`` of each frame."""
    poses = kinematics_frames(model, mujoco.MjData(model), qpos, ("geom_xpos", "geom_xmat"))
    return poses["geom_xpos"], poses["geom_xmat"]


def smooth_random_motion(robot, num_frames: int, seed: int, amplitude: float = 0.6) -> np.ndarray:
    """``(T, nq)``: the standing root, joints moving linearly between random poses (one every 30
    frames), each joint uniform within ``amplitude`` of the way from standing to its limits, so limbs
    sweep into and out of each other."""
    rng = np.random.default_rng(seed)
    low, high = robot.joint_range_rad.T
    low, high = np.where(robot.joint_limited, low, -np.pi), np.where(robot.joint_limited, high, np.pi)
    standing = robot.standing_qpos[robot.joint_qpos_adr]
    knots = standing + amplitude * (rng.uniform(low, high, size=(num_frames // 30 + 2, len(low))) - standing)
    phase = np.arange(num_frames) / 30
    index, weight = phase.astype(int), (phase % 1)[:, None]
    qpos = np.tile(robot.standing_qpos, (num_frames, 1))
    qpos[:, robot.joint_qpos_adr] = knots[index] * (1 - weight) + knots[index + 1] * weight
    return qpos


def proven_free(robot, qpos: np.ndarray) -> np.ndarray:
    poses = clip_poses(robot, qpos, self_contacts=False)
    return ~robot.measuring.separation.unproven_geoms(poses.geom_xpos, poses.geom_xmat).any(axis=1)


def test_hull_supports_climb_to_the_maximum_over_every_mesh_vertex():
    model = compile_robot("g1").model
    screen = SeparationScreen.of_model(model)
    rng = np.random.default_rng(3)
    meshes = [int(g) for g in np.unique(screen.pairs) if screen.kind[g] == _HULL]
    assert len(meshes) >= 20
    for geom in meshes:
        mesh = model.geom_dataid[geom]
        vertices = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        directions = rng.normal(size=(50, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        starts = rng.integers(screen.vert_start[geom], screen.vert_start[geom] + screen.vert_count[geom], size=50)
        for direction, start in zip(directions, starts, strict=True):
            # from the better of a random vertex and the cube-map start, then from the random vertex alone
            for climb_start in (screen.climb_start, np.full_like(screen.climb_start, start)):
                point = _support(
                    geom, screen.kind, screen.size, screen.vert_start, screen.vert_count, screen.verts,
                    screen.neighbour_start, screen.neighbours, climb_start, *direction, np.uint64(start),
                )[:3]  # fmt: skip
                assert np.dot(point, direction) == pytest.approx((vertices @ direction).max(), abs=1e-12)


def test_climb_starts_are_the_supports_at_the_centres_of_the_cells_directions_fall_in():
    model = compile_robot("g1").model
    screen = SeparationScreen.of_model(model)
    centres = _cube_cell_centres()
    cells = centres.shape[1]
    for face, i, j in np.ndindex(centres.shape[:3]):
        direction = centres[face, i, j] / np.linalg.norm(centres[face, i, j])
        assert _cube_cell(*direction, cells) == (face, i, j)
        # a direction anywhere inside the cell falls in it too
        inside = centres[face, i, j] + 0.49 * (2.0 / cells) * (np.abs(centres[face, i, j]) != 1.0)
        assert _cube_cell(*inside, cells) == (face, i, j)
    for geom in [int(g) for g in np.unique(screen.pairs) if screen.kind[g] == _HULL]:
        hull = screen.verts[screen.vert_start[geom] : screen.vert_start[geom] + screen.vert_count[geom]]
        for face, i, j in np.ndindex(centres.shape[:3]):
            values = hull.astype(np.float64) @ centres[face, i, j]
            assert values[screen.climb_start[geom, face, i, j] - screen.vert_start[geom]] == values.max()
    face, i, j = _cube_cell(np.nan, 0.3, 0.1, cells)  # a NaN direction still reads inside the map
    assert 0 <= face < 6 and 0 <= i < cells and 0 <= j < cells


PRIMITIVES_XML = """
<mujoco>
  <worldbody>
    <body pos="0 0 0"><freejoint/><geom name="sphere" type="sphere" size="0.07"/></body>
    <body pos="1 0 0"><freejoint/><geom name="capsule" type="capsule" size="0.05 0.12"/></body>
    <body pos="2 0 0"><freejoint/><geom name="ellipsoid" type="ellipsoid" size="0.05 0.09 0.13"/></body>
    <body pos="3 0 0"><freejoint/><geom name="cylinder" type="cylinder" size="0.06 0.11"/></body>
    <body pos="4 0 0"><freejoint/><geom name="box" type="box" size="0.04 0.08 0.12"/></body>
  </worldbody>
</mujoco>
"""


def surface_samples(model, geom: int, count: int) -> np.ndarray:
    """``(count, 3)`` points of the geom's surface (geom frame), dense enough to approach every support."""
    rng = np.random.default_rng(geom)
    size = model.geom_size[geom]
    unit = rng.normal(size=(count, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    name = model.geom(geom).name
    if name == "sphere":
        return size[0] * unit
    if name == "ellipsoid":
        return size * unit
    if name == "capsule":
        return size[0] * unit + np.sign(unit[:, 2:]) * [0, 0, size[1]]
    radial = unit[:, :2] / np.linalg.norm(unit[:, :2], axis=1, keepdims=True)
    if name == "cylinder":
        return np.column_stack([size[0] * radial, np.sign(unit[:, 2]) * size[1]])
    return np.sign(unit) * size  # box: its corners


def test_primitive_supports_are_the_furthest_points_of_their_shapes():
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    screen = SeparationScreen.of_model(model)
    rng = np.random.default_rng(0)
    for geom in range(model.ngeom):
        samples = surface_samples(model, geom, 200_000)
        for direction in rng.normal(size=(20, 3)):
            direction /= np.linalg.norm(direction)
            point = np.array(
                _support(geom, screen.kind, screen.size, screen.vert_start, screen.vert_count, screen.verts,
                         screen.neighbour_start, screen.neighbours, screen.climb_start, *direction, np.uint64(0))[:3]
            )  # fmt: skip
            furthest = (samples @ direction).max()
            assert point @ direction >= furthest - 1e-12, model.geom(geom).name
            assert point @ direction <= furthest + 2e-3, model.geom(geom).name


@pytest.mark.parametrize("name", PYPI_ROBOTS)
def test_screened_contacts_are_mujocos_on_motions_into_and_out_of_contact(name):
    robot = compile_robot(name)
    qpos = smooth_random_motion(robot, 600, seed=len(name))
    reference = mujoco_contacts(robot.model, qpos)
    free = proven_free(robot, qpos)
    assert (reference > 0).any() and free.any(), "the motion must have frames with and without contacts"
    assert not (free & (reference > 0)).any()
    np.testing.assert_array_equal(clip_poses(robot, qpos).self_contacts, reference)
    # and it proves nearly every frame MuJoCo finds free
    assert free.sum() >= 0.9 * (reference == 0).sum()


def test_the_screen_proves_most_frames_of_a_real_walk(lafan_dir: Path):
    robot = compile_robot("g1")
    human = load_bvh(lafan_dir / "walk4_subject1.bvh").slice_frames(0, 600)
    qpos = retarget_clip(human, robot, backend="placo").motion.qpos
    reference = mujoco_contacts(robot.model, qpos)
    free = proven_free(robot, qpos)
    assert not (free & (reference > 0)).any()
    assert free.mean() >= 0.9


def test_a_clip_screened_block_by_block_gives_the_whole_clips_answer():
    robot = compile_robot("g1")
    qpos = smooth_random_motion(robot, 300, seed=7)
    poses = clip_poses(robot, qpos, self_contacts=False)
    screen = robot.measuring.separation
    whole = screen.unproven_geoms(poses.geom_xpos, poses.geom_xmat)
    assert whole.any(axis=1).mean() > 0.1 and not whole.all(), "frames proven and frames left to MuJoCo"
    state = screen.start()
    blocks = [screen.unproven_geoms(poses.geom_xpos[a : a + 37], poses.geom_xmat[a : a + 37], state) for a in range(0, 300, 37)]
    np.testing.assert_array_equal(np.concatenate(blocks), whole)
    assert state.frames_seen[0] == 300
    # what the state carries matters: screened without it, the second half's answer differs
    fresh = screen.unproven_geoms(poses.geom_xpos[150:], poses.geom_xmat[150:])
    assert not np.array_equal(fresh, whole[150:])


GAP_XML = """
<mujoco>
  <asset>
    <mesh name="octahedron" vertex="0.1 0 0  -0.1 0 0  0 0.1 0  0 -0.1 0  0 0 0.1  0 0 -0.1"/>
  </asset>
  <worldbody>
    <body name="left">
      <joint name="left_x" type="slide" axis="1 0 0"/>
      <geom name="left_box" type="box" size="0.1 0.1 0.1" margin="0.01"/>
      <body name="left_child">
        <joint type="hinge" axis="0 0 1"/>
        <geom name="child_sphere" type="sphere" size="0.08" pos="-0.05 0 0"/>
      </body>
    </body>
    <body name="masked" pos="0 0 0.12">
      <geom name="masked_sphere" type="sphere" size="0.05" contype="2" conaffinity="2"/>
    </body>
    <body name="right" pos="0.3 0 0">
      <joint name="right_x" type="slide" axis="1 0 0"/>
      <geom name="right_mesh" type="mesh" mesh="octahedron"/>
    </body>
    <body name="ignored" pos="0.3 0.1 0">
      <geom name="ignored_capsule" type="capsule" size="0.05 0.1"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="right" body2="ignored"/>
  </contact>
</mujoco>
"""


def test_margins_and_mujocos_filters_decide_which_frames_are_free():
    """A box with a 1 cm margin and an octahedron sliding towards it, among overlapping geoms that
    MuJoCo never collides: a child body's and its parent's, bitmask-incompatible ones, an excluded
    body pair's."""
    model = mujoco.MjModel.from_xml_string(GAP_XML)
    screen = SeparationScreen.of_model(model)
    names = {tuple(sorted((model.geom(a).name, model.geom(b).name))) for a, b in collidable_pairs(model)}
    assert names == {
        ("left_box", "right_mesh"),
        ("ignored_capsule", "left_box"),
        ("child_sphere", "right_mesh"),
        ("child_sphere", "ignored_capsule"),
    }
    gaps_m = np.linspace(-0.004, 0.03, 69)  # box face at x = 0.1, octahedron tip at 0.2 + right_x
    qpos = np.zeros((len(gaps_m), model.nq))
    qpos[:, model.joint("right_x").qposadr[0]] = gaps_m - 0.1
    unproven = screen.unproven_geoms(*geom_poses(model, qpos))
    free = ~unproven.any(axis=1)
    reference = mujoco_contacts(model, qpos)
    margin = 0.01
    assert (reference[gaps_m < margin] > 0).all() and (reference[gaps_m > margin] == 0).all()
    assert not free[gaps_m <= margin + TOLERANCE_M].any()
    assert free[gaps_m > margin + 1e-3].all()
    # where a frame is not proven, only the box and the octahedron are left to MuJoCo
    box, octahedron = model.geom("left_box").id, model.geom("right_mesh").id
    assert (unproven[~free].sum(axis=1) == 2).all() and unproven[~free][:, [box, octahedron]].all()


def test_a_contact_filter_callback_leaves_every_frame_to_mujoco():
    model = mujoco.MjModel.from_xml_string(GAP_XML)
    screen = SeparationScreen.of_model(model)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    poses = data.geom_xpos[None].copy(), data.geom_xmat[None].copy()
    assert not screen.unproven_geoms(*poses).any()
    mujoco.set_mjcb_contactfilter(lambda m, d, geom1, geom2: 0)
    try:
        unproven = screen.unproven_geoms(*poses)
    finally:
        mujoco.set_mjcb_contactfilter(None)
    assert unproven[0, np.unique(screen.pairs)].all()


def test_models_with_explicit_pairs_get_no_screen():
    model = mujoco.MjModel.from_xml_string(
        GAP_XML.replace("<contact>", '<contact><pair geom1="left_box" geom2="right_mesh" margin="0.02"/>')
    )
    assert SeparationScreen.of_model(model) is None


def test_a_model_without_collidable_pairs_has_every_frame_free():
    """A model in which MuJoCo's filters pair no geoms (Menagerie's Apollo is one): here one body's
    two geoms."""
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><freejoint/><geom size="0.1"/><geom type="box" size="0.1 0.1 0.1"/></body></worldbody></mujoco>'
    )
    screen = SeparationScreen.of_model(model)
    assert len(screen.pairs) == 0
    qpos = np.tile(model.qpos0, (5, 1))
    qpos[:, 2] = np.linspace(0.0, 1.0, 5)
    assert not screen.unproven_geoms(*geom_poses(model, qpos)).any()
    np.testing.assert_array_equal(mujoco_contacts(model, qpos), 0)


def test_a_plane_is_never_proven_apart_by_its_bounding_sphere():
    """MuJoCo gives a plane a bounding radius of zero (it is unbounded): a ball resting on the floor
    metres from the plane's origin is in contact, and the screen must leave it to ``mj_collision``."""
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="0 0 1"/>'
        '<body><freejoint/><geom type="sphere" size="0.1"/></body></worldbody></mujoco>'
    )
    qpos = np.tile(model.qpos0, (40, 1))
    qpos[:, 0] = np.linspace(0.0, 8.0, 40)  # along the floor, away from the plane's origin
    qpos[:, 2] = np.where(np.arange(40) % 2, 0.09, 0.5)  # resting on it, then well above
    reference = mujoco_contacts(model, qpos)
    np.testing.assert_array_equal(reference > 0, np.arange(40) % 2 == 1)
    unproven = SeparationScreen.of_model(model).unproven_geoms(*geom_poses(model, qpos))
    assert unproven.any(axis=1)[reference > 0].all()


def test_a_nan_pose_leaves_the_pairs_it_reaches_unproven():
    robot = compile_robot("g1")
    screen = robot.measuring.separation
    poses = clip_poses(robot, np.tile(robot.standing_qpos, (3, 1)), self_contacts=False)
    assert not screen.unproven_geoms(poses.geom_xpos, poses.geom_xmat).any()  # standing: free
    geom = int(screen.pairs[0, 0])
    one = poses.geom_xpos.copy()
    one[1, geom] = np.nan
    unproven = screen.unproven_geoms(one, poses.geom_xmat)
    assert unproven[1, geom] and not unproven[0].any()
    every = poses.geom_xpos.copy()
    every[1] = np.nan  # every centre distance NaN: every two geoms near, pairs or not
    unproven = screen.unproven_geoms(every, poses.geom_xmat)
    assert unproven[1, screen.geoms].all() and not unproven[0].any()

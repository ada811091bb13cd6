"""The compiled per-frame MuJoCo loop (crossbfm.robots.mujoco_frames) against the same calls made
from Python one frame at a time, on the robots' real models."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from crossbfm.robots import compile_robot
from crossbfm.robots.mujoco_frames import contact_counts, kinematics_frames


def _random_motion(model, num_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses around the default pose: any root position and orientation, joints spread ±0.5 rad."""
    rng = np.random.default_rng(seed)
    qpos = np.tile(model.qpos0, (num_frames, 1))
    qpos[:, :3] += rng.normal(0.0, 1.0, (num_frames, 3))
    quat = rng.normal(size=(num_frames, 4))
    qpos[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    qpos[:, 7:] += rng.uniform(-0.5, 0.5, (num_frames, model.nq - 7))
    return qpos, rng.normal(0.0, 2.0, (num_frames, model.nv))


def _python_loop(model, qpos, qvel, fields):
    data = mujoco.MjData(model)
    out = {name: [] for name in fields}
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        if qvel is not None:
            data.qvel[:] = qvel[t]
            mujoco.mj_comPos(model, data)
            mujoco.mj_comVel(model, data)
        for name in fields:
            out[name].append(getattr(data, name).copy())
    return {name: np.stack(values) for name, values in out.items()}


@pytest.mark.parametrize("robot_name", ["g1", "t1"])
def test_poses_are_mujocos_bits_frame_by_frame(robot_name):
    model = compile_robot(robot_name).model
    qpos, _ = _random_motion(model, 60, seed=1)
    fields = ("xpos", "xmat", "xquat", "geom_xpos", "geom_xmat", "site_xpos")
    data = mujoco.MjData(model)
    compiled = kinematics_frames(model, data, qpos, fields)
    expected = _python_loop(model, qpos, None, fields)
    for name in fields:
        assert compiled[name].shape == (60, *getattr(data, name).shape)
        assert compiled[name].tobytes() == expected[name].tobytes(), name
    assert np.array_equal(data.qpos, qpos[-1]), "data holds the last frame"


def test_velocities_are_mujocos_bits_frame_by_frame():
    model = compile_robot("g1").model
    qpos, qvel = _random_motion(model, 60, seed=2)
    fields = ("xpos", "cvel", "subtree_com", "cdof")
    compiled = kinematics_frames(model, mujoco.MjData(model), qpos, fields, qvel)
    expected = _python_loop(model, qpos, qvel, fields)
    for name in fields:
        assert compiled[name].tobytes() == expected[name].tobytes(), name
    assert np.abs(compiled["cvel"]).max() > 0.1, "the velocities were computed"


def test_no_frames_give_empty_fields_and_bad_requests_say_what_is_wrong():
    model = compile_robot("g1").model
    data = mujoco.MjData(model)
    assert kinematics_frames(model, data, np.empty((0, model.nq)), ("xpos",))["xpos"].shape == (0, model.nbody, 3)
    qpos, qvel = _random_motion(model, 3, seed=3)
    with pytest.raises(ValueError, match=f"qpos must be \\(T, {model.nq}\\)"):
        kinematics_frames(model, data, qpos[:, :-1], ("xpos",))
    with pytest.raises(ValueError, match=f"qvel must be \\(3, {model.nv}\\)"):
        kinematics_frames(model, data, qpos, ("xpos",), qvel[:2])
    with pytest.raises(ValueError, match="'ncon' is not a contiguous float64 array"):
        kinematics_frames(model, data, qpos, ("ncon",))
    with pytest.raises(ValueError, match="no MjData fields"):
        kinematics_frames(model, data, qpos, ())


def _python_contacts(model, qpos, frames, collidable=None):
    """``ncon`` of the frames from the bindings one at a time; with ``collidable``, on a copy of the
    model with ``contype``/``conaffinity`` zeroed on the other geoms (its body bits as compiled)."""
    model = copy.copy(model)
    own = model.geom_contype.copy(), model.geom_conaffinity.copy()
    data = mujoco.MjData(model)
    counts = np.zeros(len(qpos), np.int64)
    for t in frames:
        if collidable is not None:
            model.geom_contype[:], model.geom_conaffinity[:] = own[0] * collidable[t], own[1] * collidable[t]
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        counts[t] = data.ncon
    return counts


@pytest.mark.parametrize("robot_name", ["g1", "t1"])
def test_contact_counts_are_mujocos_with_every_geom_or_only_some_colliding(robot_name):
    model = compile_robot(robot_name).model
    qpos, _ = _random_motion(model, 80, seed=4)
    frames = np.arange(0, 80, 2)
    bits = [
        array.copy()
        for array in (model.geom_contype, model.geom_conaffinity, model.body_contype, model.body_conaffinity)
    ]
    data = mujoco.MjData(model)
    every = contact_counts(model, data, qpos, frames)
    np.testing.assert_array_equal(every, _python_contacts(model, qpos, frames))
    assert (every[frames] > 0).sum() >= 5 and every[1::2].max() == 0, "contacts on the frames asked for, none elsewhere"
    assert data.ncon == every[frames[-1]], "data holds the last frame's contacts"
    # per frame, a random half of the geoms collide (fewer contacts: the mask matters)
    collidable = np.random.default_rng(5).random((80, model.ngeom)) < 0.5
    some = contact_counts(model, data, qpos, frames, collidable)
    np.testing.assert_array_equal(some, _python_contacts(model, qpos, frames, collidable))
    assert 0 < some.sum() < every.sum() / 2
    for array, own in zip(
        (model.geom_contype, model.geom_conaffinity, model.body_contype, model.body_conaffinity), bits, strict=True
    ):
        np.testing.assert_array_equal(array, own, err_msg="the model's collision bits are restored")


def test_contact_counts_of_no_frames_are_zero_and_bad_requests_say_what_is_wrong():
    model = compile_robot("g1").model
    data = mujoco.MjData(model)
    qpos, _ = _random_motion(model, 3, seed=6)
    np.testing.assert_array_equal(contact_counts(model, data, qpos, []), [0, 0, 0])
    with pytest.raises(ValueError, match="frames must lie in \\[0, 3\\)"):
        contact_counts(model, data, qpos, [3])
    with pytest.raises(ValueError, match=f"collidable must be \\(3, {model.ngeom}\\)"):
        contact_counts(model, data, qpos, [0], np.ones((2, model.ngeom), bool))

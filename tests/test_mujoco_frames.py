"""The compiled per-frame MuJoCo loop (crossbfm.robots.mujoco_frames) against the same calls made
from Python one frame at a time, on the robots' real models."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from crossbfm.robots import compile_robot
from crossbfm.robots.mujoco_frames import kinematics_frames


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

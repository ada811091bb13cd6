"""G1 observation builder: BFM-Zero's 527-d B input, checked against BFM-Zero's own sample observations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from crossbfm.bfm.g1_obs import (
    G1_BODY_NAMES,
    OBS_BLOCKS,
    OBS_DIM,
    G1ObservationBuilder,
    G1ObservationConfig,
    resample_motion,
)
from crossbfm.errors import InputError
from crossbfm.retarget.retargeter import finite_difference_qvel
from crossbfm.rotations import matrix_to_quat, quat_from_axis_angle, quat_mul, quat_rotate, quat_rotate_inverse


@pytest.fixture(scope="module")
def builder() -> G1ObservationBuilder:
    return G1ObservationBuilder()


@pytest.fixture(scope="module")
def sample(shared: Path) -> dict[str, np.ndarray]:
    path = shared / "data" / "bfm_zero" / "sample_data.npz"
    if not path.is_file():
        pytest.skip(f"BFM-Zero sample observations not found at {path}")
    data = np.load(path)
    return {
        "qpos": data["qpos"].astype(np.float64),
        "qvel": data["qvel"].astype(np.float64),
        "next_obs": np.concatenate([data["next_obs.state"], data["next_obs.privileged_state"]], axis=1),
    }


def mujoco_qvel_of_sample(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """The sample stores the root angular velocity in the world frame; MuJoCo's free joint wants body frame."""
    out = qvel.copy()
    out[:, 3:6] = quat_rotate_inverse(qpos[:, 3:7], qvel[:, 3:6])
    return out


def block_errors(obs: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    return {name: float(np.abs(obs[:, s] - reference[:, s]).mean()) for name, s in OBS_BLOCKS.items()}


def test_blocks_tile_the_observation():
    spans = sorted((s.start, s.stop) for s in OBS_BLOCKS.values())
    assert spans[0][0] == 0 and spans[-1][1] == OBS_DIM == 527
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert OBS_BLOCKS["root_ang_vel"].stop == 64  # state ends, privileged_state starts


def test_builder_checks_the_model_tree(builder):
    assert tuple(builder.model.body(b).name for b in range(1, builder.model.nbody)) == G1_BODY_NAMES
    with pytest.raises(InputError, match="head parent"):
        G1ObservationBuilder(G1ObservationConfig(head_parent_body="head"), model=builder.model)


# Mean absolute error per block, one 0.02 s control step apart (measured: dof_pos 0.019,
# dof_vel 0.30, gravity 0.0046, root angvel 0.048, height 0.0030, positions 0.0038,
# rotations 0.017, linear velocities 0.057, angular velocities 0.41).
ONE_STEP_TOLERANCE = {
    "dof_pos": 0.03,
    "dof_vel": 0.4,
    "projected_gravity": 0.008,
    "root_ang_vel": 0.07,
    "root_height": 0.005,
    "body_pos_heading": 0.006,
    "body_rot_tan_norm_heading": 0.025,
    "body_lin_vel_heading": 0.08,
    "body_ang_vel_heading": 0.5,
}


def test_sample_observations_match_block_by_block(builder, sample):
    obs = builder.build(sample["qpos"], mujoco_qvel_of_sample(sample["qpos"], sample["qvel"]))
    assert obs.shape == (1000, 527) and obs.dtype == np.float32
    errors = block_errors(obs, sample["next_obs"])
    # a row paired with another sample: what "unrelated" looks like for each block
    shuffled = block_errors(obs, sample["next_obs"][np.random.default_rng(0).permutation(1000)])
    for name, tolerance in ONE_STEP_TOLERANCE.items():
        assert errors[name] < tolerance, (name, errors[name])
        assert errors[name] < 0.5 * shuffled[name], (name, errors[name], shuffled[name])


def test_sample_root_angular_velocity_is_world_frame(builder, sample):
    """privileged root angvel = yaw^-1 * state[61:64] exactly, and child bodies agree with a world-frame root."""
    state_ang = sample["next_obs"][:, OBS_BLOCKS["root_ang_vel"]].astype(np.float64)
    privileged_root_ang = sample["next_obs"][:, OBS_BLOCKS["body_ang_vel_heading"]][:, :3].astype(np.float64)
    np.testing.assert_allclose(privileged_root_ang[:, 2], state_ang[:, 2], atol=1e-5)
    np.testing.assert_allclose(
        np.linalg.norm(privileged_root_ang[:, :2], axis=1), np.linalg.norm(state_ang[:, :2], axis=1), atol=1e-5
    )
    qpos, qvel = sample["qpos"], sample["qvel"]
    as_world = block_errors(builder.build(qpos, mujoco_qvel_of_sample(qpos, qvel)), sample["next_obs"])
    as_body = block_errors(builder.build(qpos, qvel), sample["next_obs"])
    assert as_world["body_lin_vel_heading"] < 0.75 * as_body["body_lin_vel_heading"]
    body_frame = G1ObservationBuilder(G1ObservationConfig(root_angular_velocity_frame="body"), model=builder.model)
    body_state = block_errors(body_frame.build(qpos, mujoco_qvel_of_sample(qpos, qvel)), sample["next_obs"])
    assert as_world["root_ang_vel"] < 0.3 * body_state["root_ang_vel"]


def test_same_time_pose_reconstruction_is_exact(builder, sample):
    """Pose rebuilt from next_obs itself (root in its heading frame) reproduces the pose blocks."""
    next_obs = sample["next_obs"].astype(np.float64)
    root_rot = next_obs[:, OBS_BLOCKS["body_rot_tan_norm_heading"]][:, :6]
    tangent, normal = root_rot[:, :3], root_rot[:, 3:]
    root_quat = matrix_to_quat(np.stack([tangent, np.cross(normal, tangent), normal], axis=-1))
    qpos = np.zeros((len(next_obs), 36))
    qpos[:, 2] = next_obs[:, OBS_BLOCKS["root_height"]][:, 0]
    qpos[:, 3:7] = root_quat
    qpos[:, 7:] = next_obs[:, OBS_BLOCKS["dof_pos"]] + np.asarray(builder.config.default_dof_pos_rad)
    obs = builder.build(qpos, np.zeros((len(qpos), 35)))
    errors = block_errors(obs, sample["next_obs"])
    assert errors["body_rot_tan_norm_heading"] < 5e-4
    assert errors["projected_gravity"] < 1e-5
    pos = OBS_BLOCKS["body_pos_heading"]
    per_body = np.abs(obs[:, pos] - sample["next_obs"][:, pos]).reshape(-1, 30, 3).mean(axis=(0, 2))
    # BFM-Zero's G1 places waist_roll_link / torso_link origins ~9 mm from Menagerie's rev 1.0
    # model (their sum, hence the arms, agrees); the head rides on the torso.
    names = list(G1_BODY_NAMES[1:]) + ["head_link"]
    shifted = [names.index(n) for n in ("waist_roll_link", "torso_link", "head_link")]
    assert np.delete(per_body, shifted).max() < 0.002, per_body
    assert per_body[shifted].max() < 0.012, per_body


def random_motion(num_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    qpos = np.zeros((num_frames, 36))
    qpos[:, :3] = rng.normal(size=(num_frames, 3)) * [1.0, 1.0, 0.05] + [0.0, 0.0, 0.75]
    axis = rng.normal(size=(num_frames, 3))
    qpos[:, 3:7] = quat_from_axis_angle(
        axis / np.linalg.norm(axis, axis=1, keepdims=True), rng.uniform(0, 1, num_frames)
    )
    qpos[:, 7:] = rng.uniform(-0.5, 0.5, size=(num_frames, 29))
    return qpos, rng.normal(size=(num_frames, 35))


@pytest.mark.parametrize("frame", ["body", "world"])
def test_heading_and_position_invariance(builder, frame):
    """Yawing and shifting the whole motion changes nothing but a world-frame root angular velocity."""
    qpos, qvel = random_motion(40, seed=1)
    yaw = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(1.1))
    moved_qpos, moved_qvel = qpos.copy(), qvel.copy()
    moved_qpos[:, :3] = quat_rotate(yaw, qpos[:, :3]) + [3.0, -2.0, 0.0]
    moved_qpos[:, 3:7] = quat_mul(np.broadcast_to(yaw, (40, 4)), qpos[:, 3:7])
    moved_qvel[:, :3] = quat_rotate(yaw, qvel[:, :3])
    b = G1ObservationBuilder(G1ObservationConfig(root_angular_velocity_frame=frame), model=builder.model)
    obs, moved = b.build(qpos, qvel), b.build(moved_qpos, moved_qvel)
    changed = np.abs(obs - moved).max(axis=0) > 1e-4
    expected = np.zeros(OBS_DIM, dtype=bool)
    if frame == "world":
        expected[OBS_BLOCKS["root_ang_vel"].start : OBS_BLOCKS["root_ang_vel"].start + 2] = True  # x, y rotate
    np.testing.assert_array_equal(changed, expected)


def test_resample_30_to_50_hz(builder):
    qpos, _ = random_motion(31, seed=2)
    qpos[:, :3] = np.linspace(0, 1, 31)[:, None] * [1.0, 2.0, 0.0]  # linear in time: interpolation is exact
    qvel = finite_difference_qvel(builder.model, qpos, 1 / 30.0)
    out_qpos, out_qvel = resample_motion(qpos, qvel, 30.0, 50.0)
    assert out_qpos.shape == (51, 36) and out_qvel.shape == (51, 35)  # 1 s at 50 Hz, both ends included
    np.testing.assert_allclose(out_qpos[[0, -1]], qpos[[0, -1]], atol=1e-9)
    np.testing.assert_allclose(out_qpos[:, :2], np.linspace(0, 1, 51)[:, None] * [1.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(out_qpos[:, 3:7], axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(out_qvel[:, :2], np.broadcast_to([1.0, 2.0], (51, 2)), atol=1e-9)


def test_bad_motion_names_the_frame(builder):
    qpos, qvel = random_motion(10, seed=3)
    qpos[7, 12] = np.nan
    with pytest.raises(InputError, match="frame 7"):
        builder.build(qpos, qvel)
    with pytest.raises(InputError, match=r"qpos \(T, 36\)"):
        builder.build(qpos[:, :30], qvel)


def test_body_velocities_match_mujoco_object_velocity(builder):
    import mujoco

    qpos, qvel = random_motion(5, seed=4)
    states = builder.body_states(qpos, qvel)
    m, d = builder.model, mujoco.MjData(builder.model)
    spatial = np.zeros(6)
    for t in range(5):
        d.qpos[:], d.qvel[:] = qpos[t], qvel[t]
        mujoco.mj_forward(m, d)
        for body in range(1, m.nbody):
            mujoco.mj_objectVelocity(
                m, d, mujoco.mjtObj.mjOBJ_XBODY, body, spatial, 0
            )  # [ang, lin] at the body origin, world axes
            np.testing.assert_allclose(states.ang_vel_w[t, body - 1], spatial[:3], atol=1e-9)
            np.testing.assert_allclose(states.lin_vel_w[t, body - 1], spatial[3:], atol=1e-9)
        torso = m.body("torso_link").id
        head_w = d.xpos[torso] + d.xmat[torso].reshape(3, 3) @ np.array([0.0, 0.0, 0.35])
        np.testing.assert_allclose(states.pos_w[t, 30], head_w, atol=1e-9)
        omega = states.ang_vel_w[t, torso - 1]
        np.testing.assert_allclose(
            states.lin_vel_w[t, 30], states.lin_vel_w[t, torso - 1] + np.cross(omega, head_w - d.xpos[torso]), atol=1e-9
        )

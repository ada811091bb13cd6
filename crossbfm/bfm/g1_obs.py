"""BFM-Zero's 527-d backward-map input for the Unitree G1, built from MuJoCo motion.

Input motion follows MuJoCo's conventions: ``qpos`` (T, 36) = root position [m] (world), root
``quat_wxyz`` (body -> world), 29 joint angles [rad]; ``qvel`` (T, 35) = root linear velocity
[m/s] (world frame), root angular velocity [rad/s] (*body* frame, MuJoCo's free joint), 29 joint
velocities [rad/s]. Joints are in G1 order (= MuJoCo qpos order of the Menagerie model).

Observation = concat(state 64, privileged_state 463), term by term (:data:`OBS_BLOCKS`):

* state: joint angles minus the default pose (29), joint velocities (29), gravity direction in the
  root frame (3), root angular velocity (3) in the frame chosen by
  :attr:`G1ObservationConfig.root_angular_velocity_frame`.
* privileged_state, every vector in the root *heading* frame (world rotated by minus the root
  yaw, origin at the root): root height (1), positions of the 30 bodies other than the root
  relative to it (30x3), body rotations as 6D tangent-normal (31x6), body-origin linear velocities
  (31x3), body angular velocities (31x3). The 31 bodies are the 30 G1 links in MuJoCo tree order
  plus a virtual ``head_link`` rigidly attached to ``torso_link`` at ``head_offset_m``.

Root angular velocity frame: BFM-Zero's public sample (``sample_data.npz``) satisfies
``privileged root angular velocity == heading_inv * state[61:64]`` exactly, and its child-body
velocities are reproduced by MuJoCo kinematics only when the stored root angular velocity is read
as *world*-frame (tests/test_bfm_obs.py shows both). The default is therefore ``"world"``;
``"body"`` (MuJoCo's free-joint convention, what the actor's proprioception uses) is explicit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.bfm.configs import G1_JOINT_NAMES, G1ObservationConfig
from crossbfm.errors import InputError
from crossbfm.robots.kinematics import body_trajectories_w
from crossbfm.rotations import (
    heading_quat,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_rotate_inverse,
    quat_slerp,
    quat_to_tangent_normal,
)

G1_BODY_NAMES: tuple[str, ...] = ("pelvis",) + tuple(
    "torso_link" if name == "waist_pitch_joint" else name.replace("_joint", "_link") for name in G1_JOINT_NAMES
)
"""The 30 G1 links in MuJoCo tree order (root first); joint k moves body k + 1 (waist pitch: the torso)."""

NUM_JOINTS = 29
NUM_BODIES = 31  # 30 links + virtual head
STATE_DIM = 64
PRIVILEGED_DIM = 463
OBS_DIM = STATE_DIM + PRIVILEGED_DIM

OBS_BLOCKS: dict[str, slice] = {
    "dof_pos": slice(0, 29),
    "dof_vel": slice(29, 58),
    "projected_gravity": slice(58, 61),
    "root_ang_vel": slice(61, 64),
    "root_height": slice(64, 65),
    "body_pos_heading": slice(65, 155),
    "body_rot_tan_norm_heading": slice(155, 341),
    "body_lin_vel_heading": slice(341, 434),
    "body_ang_vel_heading": slice(434, 527),
}
"""Term layout of the 527-d observation (state terms first, then privileged terms)."""

VELOCITY_BLOCKS: tuple[str, ...] = ("dof_vel", "root_ang_vel", "body_lin_vel_heading", "body_ang_vel_heading")


@dataclass(frozen=True)
class BodyStates:
    """World-frame states of the 31 observation bodies (30 links + head), all (T, 31, k)."""

    pos_w: np.ndarray  # (T, 31, 3) [m]
    quat_wxyz_w: np.ndarray  # (T, 31, 4) body -> world
    lin_vel_w: np.ndarray  # (T, 31, 3) [m/s] of the body origin
    ang_vel_w: np.ndarray  # (T, 31, 3) [rad/s]


class G1ObservationBuilder:
    """Builds BFM-Zero's B input from G1 ``qpos``/``qvel`` sequences (MuJoCo kinematics per frame)."""

    obs_dim = OBS_DIM

    def __init__(self, config: G1ObservationConfig | None = None, model=None):
        from crossbfm.bfm.g1_model import load_g1_model

        self.config = config or G1ObservationConfig()
        self.model = model if model is not None else load_g1_model()
        m = self.model
        if m.nq != 36 or m.nv != 35:
            raise InputError(f"G1 model must have nq=36, nv=35 (floating base + 29 joints); got nq={m.nq}, nv={m.nv}")
        joint_names = tuple(m.joint(j).name for j in range(1, m.njnt))
        if joint_names != G1_JOINT_NAMES:
            raise InputError(f"G1 model joints {joint_names} differ from the BFM-Zero order {G1_JOINT_NAMES}")
        body_names = tuple(m.body(b).name for b in range(1, m.nbody))
        if body_names != G1_BODY_NAMES:
            raise InputError(f"G1 model bodies {body_names} differ from the BFM-Zero order {G1_BODY_NAMES}")
        if self.config.head_parent_body not in G1_BODY_NAMES:
            raise InputError(f"head parent {self.config.head_parent_body!r} is not a G1 body; bodies: {G1_BODY_NAMES}")
        if len(self.config.default_dof_pos_rad) != NUM_JOINTS:
            raise InputError(
                f"default_dof_pos_rad needs {NUM_JOINTS} values, got {len(self.config.default_dof_pos_rad)}"
            )
        self._head_parent = G1_BODY_NAMES.index(self.config.head_parent_body)

    def body_states(self, qpos: np.ndarray, qvel: np.ndarray) -> BodyStates:
        """World-frame poses and velocities of the 31 bodies for every frame of (T, 36)/(T, 35)."""
        links = body_trajectories_w(self.model, qpos, qvel, where="G1 motion")
        pos, quat = links.body_pos_w, links.body_quat_w
        ang_vel, lin_vel = links.body_ang_vel_w, links.body_lin_vel_w
        head = self._head_parent
        head_pos = pos[:, head] + quat_rotate(quat[:, head], np.asarray(self.config.head_offset_m))
        pos = np.concatenate([pos, head_pos[:, None]], axis=1)
        quat = np.concatenate([quat, quat[:, head : head + 1]], axis=1)
        # the virtual head is rigidly attached to its parent: same angular velocity, lever-arm linear
        head_ang = ang_vel[:, head]
        head_lin = lin_vel[:, head] + np.cross(head_ang, head_pos - links.body_pos_w[:, head])
        ang_vel = np.concatenate([ang_vel, head_ang[:, None]], axis=1)
        lin_vel = np.concatenate([lin_vel, head_lin[:, None]], axis=1)
        return BodyStates(pos_w=pos, quat_wxyz_w=quat, lin_vel_w=lin_vel, ang_vel_w=ang_vel)

    def build(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Observations (T, 527) float32 of motion ``qpos`` (T, 36) / ``qvel`` (T, 35)."""
        qpos, qvel = _check_motion(qpos, qvel)
        bodies = self.body_states(qpos, qvel)
        num_frames = len(qpos)
        root_quat = quat_normalize(qpos[:, 3:7])
        root_ang_vel_body = qvel[:, 3:6]
        if self.config.root_angular_velocity_frame == "world":
            root_ang_vel = quat_rotate(root_quat, root_ang_vel_body)
        else:
            root_ang_vel = root_ang_vel_body
        gravity_root = quat_rotate_inverse(root_quat, np.broadcast_to([0.0, 0.0, -1.0], (num_frames, 3)))
        heading_inv = np.broadcast_to(quat_conj(heading_quat(root_quat))[:, None], (num_frames, NUM_BODIES, 4))
        rel_pos = quat_rotate(heading_inv, bodies.pos_w - bodies.pos_w[:, :1])[:, 1:]
        rot = quat_to_tangent_normal(quat_mul(heading_inv, bodies.quat_wxyz_w))
        lin_vel = quat_rotate(heading_inv, bodies.lin_vel_w)
        ang_vel = quat_rotate(heading_inv, bodies.ang_vel_w)
        terms = [
            qpos[:, 7:] - np.asarray(self.config.default_dof_pos_rad),
            qvel[:, 6:],
            gravity_root,
            root_ang_vel,
            qpos[:, 2:3],
            rel_pos.reshape(num_frames, -1),
            rot.reshape(num_frames, -1),
            lin_vel.reshape(num_frames, -1),
            ang_vel.reshape(num_frames, -1),
        ]
        return np.concatenate(terms, axis=1).astype(np.float32)


def _check_motion(qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    qpos = np.asarray(qpos, dtype=np.float64)
    qvel = np.asarray(qvel, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 36 or qvel.shape != (len(qpos), 35):
        raise InputError(f"G1 motion needs qpos (T, 36) and qvel (T, 35); got {qpos.shape} and {qvel.shape}")
    bad = ~(np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1))
    if bad.any():
        raise InputError(f"G1 motion has non-finite values at frame {int(np.argmax(bad))}")
    norms = np.linalg.norm(qpos[:, 3:7], axis=1)
    if (norms < 1e-6).any():
        raise InputError(f"G1 motion has a zero root quaternion at frame {int(np.argmax(norms < 1e-6))}")
    return qpos, qvel


def resample_motion(qpos: np.ndarray, qvel: np.ndarray, fps: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Motion at ``fps`` -> ``rate_hz`` on times ``k / rate_hz`` within the clip (first frame at 0 s).

    Positions, joint angles and velocities are interpolated linearly, the root orientation by
    slerp. Returns qpos (T', 36) and qvel (T', 35), T' = floor((T - 1) * rate_hz / fps) + 1.
    """
    qpos, qvel = _check_motion(qpos, qvel)
    if len(qpos) < 2:
        raise InputError(f"cannot resample a motion of {len(qpos)} frame(s)")
    duration_s = (len(qpos) - 1) / fps
    times_s = np.arange(int(np.floor(duration_s * rate_hz + 1e-9)) + 1) / rate_hz
    position = times_s * fps
    lower = np.minimum(np.floor(position).astype(int), len(qpos) - 2)
    fraction = position - lower
    upper = lower + 1

    def lerp(x: np.ndarray) -> np.ndarray:
        return x[lower] + fraction[:, None] * (x[upper] - x[lower])

    qpos_out = lerp(qpos)
    qpos_out[:, 3:7] = quat_slerp(quat_normalize(qpos[lower, 3:7]), quat_normalize(qpos[upper, 3:7]), fraction)
    return qpos_out, lerp(qvel)

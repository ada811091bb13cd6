"""Per clip x robot motion file in the mjlab / BeyondMimic layout (``.npz``), with the latent.

Arrays (``T`` frames, ``n`` actuated joints in qpos order, ``B`` bodies in MuJoCo order without
the world body; float32 like BeyondMimic's ``csv_to_npz``):

============== =========== ==========================================================
key            shape       content
============== =========== ==========================================================
fps            (1,)        frame rate [Hz]
joint_pos      (T, n)      joint angles [rad]
joint_vel      (T, n)      joint velocities [rad/s] (the retarget's qvel)
body_pos_w     (T, B, 3)   body origins in the world [m]
body_quat_w    (T, B, 4)   body orientations, wxyz
body_lin_vel_w (T, B, 3)   body origin velocities [m/s]
body_ang_vel_w (T, B, 3)   body angular velocities, world frame [rad/s]
latent         (T, d)      the G1 source latent z* of each frame (absent without labels)
joint_names    (n,)        extra: names, so the file is self-describing
body_names     (B,)        extra
============== =========== ==========================================================

Written byte-deterministically: numpy's ``savez`` stamps the current time into the zip, so the
zip is written here with fixed entry times.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from crossbfm.robots.kinematics import body_trajectories_w

ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def motion_arrays(robot_model, qpos: np.ndarray, qvel: np.ndarray, fps: float, latent: np.ndarray | None, where: str) -> dict[str, np.ndarray]:
    """The layout's arrays from ``qpos (T, nq)``, ``qvel (T, nv)`` of a :class:`~crossbfm.robots.RobotModel`."""
    bodies = body_trajectories_w(robot_model.model, qpos, qvel, where)
    arrays = {
        "fps": np.array([fps], dtype=np.float64),
        "joint_pos": qpos[:, robot_model.joint_qpos_adr].astype(np.float32),
        "joint_vel": np.asarray(qvel)[:, robot_model.joint_dof_adr].astype(np.float32),
        "body_pos_w": bodies.body_pos_w.astype(np.float32),
        "body_quat_w": bodies.body_quat_w.astype(np.float32),
        "body_lin_vel_w": bodies.body_lin_vel_w.astype(np.float32),
        "body_ang_vel_w": bodies.body_ang_vel_w.astype(np.float32),
        "joint_names": np.array(robot_model.joint_names),
        "body_names": np.array(bodies.body_names),
    }
    if latent is not None:
        arrays["latent"] = np.asarray(latent, dtype=np.float32)
    return arrays


def write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An ``np.load``-able ``.npz`` with sorted entries and fixed times (same arrays, same bytes)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with zipfile.ZipFile(tmp, "w") as archive:
        for name in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue(), compresslevel=6)
    tmp.replace(path)

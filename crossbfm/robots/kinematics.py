"""Body trajectories of a robot motion from its ``qpos`` / ``qvel``, computed by MuJoCo.

One place turns joint-space motion into per-body world poses and velocities: the viewer poses
its meshes with :func:`body_poses_w`; the release's BeyondMimic export and the BFM-Zero
observation builder use :func:`body_trajectories_w`. Bodies are the model's bodies in MuJoCo order without the world
body (index ``b`` here is MuJoCo body ``b + 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.errors import InputError


@dataclass(frozen=True)
class BodyTrajectories:
    """World-frame trajectories of every body (``B = nbody - 1``), ``T`` frames.

    Attributes:
        body_names: ``(B,)`` in MuJoCo order.
        body_pos_w: ``(T, B, 3)`` body frame origins [m].
        body_quat_w: ``(T, B, 4)`` body orientations, ``wxyz``.
        body_lin_vel_w: ``(T, B, 3)`` linear velocity of the body origin [m/s] (``None`` without qvel).
        body_ang_vel_w: ``(T, B, 3)`` angular velocity in the world frame [rad/s] (``None`` without qvel).
    """

    body_names: tuple[str, ...]
    body_pos_w: np.ndarray
    body_quat_w: np.ndarray
    body_lin_vel_w: np.ndarray | None = None
    body_ang_vel_w: np.ndarray | None = None


def _check_qpos(model, qpos: np.ndarray, where: str) -> np.ndarray:
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise InputError(f"{where}: qpos must be (T, {model.nq}), got {qpos.shape}")
    if not np.isfinite(qpos).all():
        frame = int(np.argwhere(~np.isfinite(qpos))[0, 0])
        raise InputError(f"{where}: non-finite qpos at frame {frame}")
    return qpos


def body_names(model) -> tuple[str, ...]:
    return tuple(model.body(b).name or f"body{b}" for b in range(1, model.nbody))


def body_poses_w(model, qpos: np.ndarray, where: str = "motion") -> BodyTrajectories:
    """Body poses of every frame (``mj_kinematics`` per frame); ``qpos`` is ``(T, nq)``."""
    import mujoco

    from crossbfm.robots.mujoco_frames import kinematics_frames

    qpos = _check_qpos(model, qpos, where)
    poses = kinematics_frames(model, mujoco.MjData(model), qpos, ("xpos", "xquat"))
    pos, quat = np.ascontiguousarray(poses["xpos"][:, 1:]), np.ascontiguousarray(poses["xquat"][:, 1:])
    return BodyTrajectories(body_names(model), pos, quat)


def body_trajectories_w(model, qpos: np.ndarray, qvel: np.ndarray, where: str = "motion") -> BodyTrajectories:
    """Poses and velocities of every body: ``qpos (T, nq)``, ``qvel (T, nv)``.

    Velocities are MuJoCo's body-frame-origin velocities in world axes (what ``mj_objectVelocity``
    gives for ``mjOBJ_XBODY``, the link velocities mjlab's motion files hold): from ``cvel`` after
    ``mj_kinematics``, ``mj_comPos`` and ``mj_comVel``, moved from the subtree centre of mass of
    each body's root to the body origin, ``v_origin = v_com + ω × (x_origin - x_com)``.
    """
    import mujoco

    from crossbfm.robots.mujoco_frames import kinematics_frames

    qpos = _check_qpos(model, qpos, where)
    qvel = np.asarray(qvel, dtype=np.float64)
    if qvel.shape != (len(qpos), model.nv):
        raise InputError(f"{where}: qvel must be ({len(qpos)}, {model.nv}), got {qvel.shape}")
    frames = kinematics_frames(model, mujoco.MjData(model), qpos, ("xpos", "xquat", "cvel", "subtree_com"), qvel)
    pos, quat = np.ascontiguousarray(frames["xpos"][:, 1:]), np.ascontiguousarray(frames["xquat"][:, 1:])
    cvel = frames["cvel"][:, 1:]  # [angular, linear] at the root subtree's COM
    com = frames["subtree_com"][:, model.body_rootid[1:]]
    ang = cvel[..., :3]
    lin = cvel[..., 3:] + np.cross(ang, pos - com)
    return BodyTrajectories(body_names(model), pos, quat, lin, ang)

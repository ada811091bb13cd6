"""World frames of fixed robot poses (the standing pose above all), kept per compiled robot.

Target construction reads the standing pose's body and geom frames in several places on every
clip, and the hand targets one more fixed pose (wrists at zero). A new ``mujoco.MjData`` costs
~2.6 ms on G1 against ~12 µs for one ``mj_kinematics``, so each pose is computed once per
:class:`~crossbfm.robots.model.RobotModel` (weakly keyed: freed with the robot); its arrays are
read-only. Only for poses fixed by the robot: every distinct ``qpos`` stays in the cache.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from crossbfm.robots.model import RobotModel


@dataclass(frozen=True)
class PoseFrames:
    """``mj_kinematics`` of one pose, read-only: body origins ``xpos`` ``(nbody, 3)`` [m] and
    rotations ``xmat`` ``(nbody, 9)``, geom origins ``geom_xpos`` ``(ngeom, 3)`` [m] and rotations
    ``geom_xmat`` ``(ngeom, 9)`` (the names of ``mujoco.MjData``'s fields, so it reads like one)."""

    xpos: np.ndarray
    xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray


_POSES: weakref.WeakKeyDictionary[RobotModel, dict[bytes, PoseFrames]] = weakref.WeakKeyDictionary()


def pose_frames(robot: RobotModel, qpos: np.ndarray) -> PoseFrames:
    """The frames of ``robot`` at ``qpos`` ``(nq,)``, computed on the first call for that pose."""
    import mujoco

    qpos = np.asarray(qpos, dtype=np.float64)
    poses = _POSES.setdefault(robot, {})
    key = qpos.tobytes()
    if key not in poses:
        data = mujoco.MjData(robot.model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(robot.model, data)
        arrays = [np.array(a) for a in (data.xpos, data.xmat, data.geom_xpos, data.geom_xmat)]
        for array in arrays:
            array.setflags(write=False)
        poses[key] = PoseFrames(*arrays)
    return poses[key]


def standing_frames(robot: RobotModel) -> PoseFrames:
    """The frames of ``robot``'s standing pose (``robot.standing_qpos``)."""
    return pose_frames(robot, robot.standing_qpos)

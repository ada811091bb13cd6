"""Retargeted robot motion: one MCAP file per clip x robot (``motion.mcap``), on the human timeline.

Contents:

* channel ``/robot/motion`` (:data:`ROBOT_FRAME`): one message per human frame, at exactly the
  human file's log time (``frame_log_time_ns``): root position (Z-up metres) and quaternion
  (``wxyz``), ``qpos`` (MuJoCo order: root 7 then joints), ``qvel`` (MuJoCo convention: root
  linear velocity in the world frame, angular velocity in the root frame, then joint rates;
  central finite differences) and the 8 key bodies' world positions (absent ones are NaN).
* channel metadata: clip, robot, fps, ``joint_names`` / ``key_bodies`` / ``key_present`` (JSON).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossbfm.datasets.human_mcap import frame_log_time_ns
from crossbfm.datasets.mcap_io import Field, McapReader, McapWriter, MessageType
from crossbfm.datasets.timeline import ClipTimeline
from crossbfm.errors import InputError

MOTION_TOPIC = "/robot/motion"
ROBOT_FRAME = MessageType(
    "crossbfm.robot.RobotFrame",
    (
        Field("frame", "int64", doc="frame index in the human clip"),
        Field("timestamp_s", "double", doc="frame / fps"),
        Field("root_pos_w", "double", repeated=True, doc="(3,) root body position, Z-up metres"),
        Field("root_quat_wxyz", "double", repeated=True, doc="(4,) root body rotation"),
        Field("qpos", "double", repeated=True, doc="(nq,) MuJoCo generalized positions"),
        Field("qvel", "double", repeated=True, doc="(nv,) MuJoCo generalized velocities, finite differences"),
        Field("key_body_pos_w", "double", repeated=True, doc="(8*3,) key body positions, NaN where absent"),
    ),
    doc="One frame of a robot motion retargeted from a human clip.",
)


@dataclass(frozen=True, eq=False)
class RobotMotion(ClipTimeline):
    """A robot motion on a human clip's timeline.

    Attributes:
        clip / robot: Names. fps: Frame rate [Hz]. start_frame: index of row 0 in the clip.
        joint_names: ``(n,)`` actuated joints in qpos order (``qpos[:, 7:]``).
        key_present: ``(8,)`` which key bodies the robot has (:data:`KEY_BODIES` order).
        qpos: ``(T, 7 + n)``; qvel: ``(T, 6 + n)``; key_body_pos_w: ``(T, 8, 3)`` [m].
    """

    clip: str
    robot: str
    fps: float
    joint_names: tuple[str, ...]
    key_present: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    key_body_pos_w: np.ndarray
    start_frame: int = 0

    @property
    def num_frames(self) -> int:
        return self.qpos.shape[0]

    @property
    def root_pos_w(self) -> np.ndarray:
        """``(T, 3)``."""
        return self.qpos[:, :3]

    @property
    def root_quat_w(self) -> np.ndarray:
        """``(T, 4)`` ``wxyz``."""
        return self.qpos[:, 3:7]

    @property
    def joint_pos_rad(self) -> np.ndarray:
        """``(T, n)``."""
        return self.qpos[:, 7:]


def write_robot_motion(path: str | Path, motion: RobotMotion) -> None:
    """Write atomically and byte-deterministically."""
    from crossbfm.robots.slots import KEY_BODIES

    frames = motion.frame_indices
    metadata = {
        "clip": motion.clip,
        "robot": motion.robot,
        "fps": repr(motion.fps),
        "joint_names": json.dumps(list(motion.joint_names)),
        "key_bodies": json.dumps(list(KEY_BODIES)),
        "key_present": json.dumps([bool(x) for x in motion.key_present]),
    }
    with McapWriter(path) as out:
        out.add_channel(MOTION_TOPIC, ROBOT_FRAME, metadata)
        out.write_frames(
            MOTION_TOPIC,
            frame_log_time_ns(frames, motion.fps),
            frame=frames,
            timestamp_s=motion.timestamps_s,
            root_pos_w=motion.root_pos_w,
            root_quat_wxyz=motion.root_quat_w,
            qpos=motion.qpos,
            qvel=motion.qvel,
            key_body_pos_w=motion.key_body_pos_w,
        )


def read_robot_motion(path: str | Path, start_s: float | None = None, end_s: float | None = None) -> RobotMotion:
    """The frames with timestamps in ``[start_s, end_s)`` (the whole motion by default)."""
    with McapReader(path) as mcap_in:
        meta = mcap_in.channel_metadata(MOTION_TOPIC)
        start_ns = None if start_s is None else round(start_s * 1e9)
        end_ns = None if end_s is None else round(end_s * 1e9)
        arrays = mcap_in.read_arrays(MOTION_TOPIC, start_ns, end_ns, fields=("frame", "qpos", "qvel", "key_body_pos_w"))
    if arrays["log_time_ns"].size == 0:
        raise InputError(f"{path}: robot {meta.get('robot')!r} clip {meta.get('clip')!r} has no frames in [{start_s}, {end_s}) s")
    return RobotMotion(
        clip=meta["clip"],
        robot=meta["robot"],
        fps=float(meta["fps"]),
        joint_names=tuple(json.loads(meta["joint_names"])),
        key_present=np.array(json.loads(meta["key_present"]), dtype=bool),
        qpos=arrays["qpos"],
        qvel=arrays["qvel"],
        key_body_pos_w=arrays["key_body_pos_w"].reshape(-1, 8, 3),
        start_frame=int(arrays["frame"][0]),
    )

"""Human-motion MCAP: one file per clip (``human.mcap``), written and read through :mod:`mcap_io`.

One file per clip rather than per corpus: a clip is the unit of caching (a changed source file
rebuilds one file), of parallel work and of the train/validation split; later stages read whole
clips or time ranges of one clip.

Contents:

* channel ``/human/motion`` (:data:`HUMAN_FRAME`): one message per frame at
  ``log_time = round(frame * 1e9 / fps)`` ns: frame index, time [s], root pose and every joint's
  global position (Z-up, metres) and rotation (``wxyz``), flattened joint-major.
* metadata ``crossbfm.clip``: clip, behaviour, take, subject, fps, frames, duration, source, source
  file and its sha256 (the split lives in the ingest stage's ``catalog.json``: it depends on all clips).
* metadata ``crossbfm.skeleton``: ``joint_names`` / ``parents`` / ``offsets_m`` as JSON strings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crossbfm.datasets.catalog import ClipInfo
from crossbfm.datasets.human import HumanMotion, Skeleton
from crossbfm.datasets.mcap_io import Field, McapReader, McapWriter, MessageType
from crossbfm.errors import InputError
from crossbfm.pipeline.stage import StageEntry

MOTION_TOPIC = "/human/motion"
HUMAN_FRAME = MessageType(
    "crossbfm.human.HumanFrame",
    (
        Field("frame", "int64", doc="frame index in the clip"),
        Field("timestamp_s", "double", doc="frame / fps"),
        Field("root_pos_w", "double", repeated=True, doc="(3,) pelvis position, Z-up metres"),
        Field("root_quat_wxyz", "double", repeated=True, doc="(4,) pelvis rotation"),
        Field("joint_pos_w", "double", repeated=True, doc="(J*3,) global joint positions, joint-major"),
        Field("joint_quat_wxyz", "double", repeated=True, doc="(J*4,) global joint rotations"),
    ),
    doc="One frame of human motion in the CrossBFM world frame (Z-up, right-handed, metres).",
)


def frame_log_time_ns(frames: np.ndarray, fps: float) -> np.ndarray:
    """``(T,)`` int64 log time of frame indices."""
    return np.round(np.asarray(frames, dtype=np.float64) * (1e9 / fps)).astype(np.int64)


def frame_arrays(motion: HumanMotion) -> dict[str, np.ndarray]:
    """The :data:`HUMAN_FRAME` fields of every frame of ``motion``, as columns."""
    return {
        "frame": motion.frame_indices,
        "timestamp_s": motion.timestamps_s,
        "root_pos_w": motion.root_pos_w,
        "root_quat_wxyz": motion.root_quat_w,
        "joint_pos_w": motion.joint_pos_w,
        "joint_quat_wxyz": motion.joint_quat_w,
    }


def write_human_motion(path: str | Path, motion: HumanMotion, info: ClipInfo) -> None:
    """Write one clip (atomically, byte-deterministic)."""
    with McapWriter(path) as out:
        out.add_channel(MOTION_TOPIC, HUMAN_FRAME, {"clip": motion.clip, "fps": repr(motion.fps)})
        out.write_frames(MOTION_TOPIC, frame_log_time_ns(motion.frame_indices, motion.fps), **frame_arrays(motion))
        out.add_metadata("crossbfm.clip", {k: str(v) for k, v in info.to_json().items()})
        out.add_metadata("crossbfm.skeleton", {k: json.dumps(v) for k, v in motion.skeleton.to_json().items()})


def read_clip_info(path: str | Path) -> ClipInfo:
    with McapReader(path) as mcap_in:
        record = mcap_in.metadata("crossbfm.clip")
    types = {"take": int, "subject": int, "num_frames": int, "fps": float, "duration_s": float}
    return ClipInfo.from_json({k: types.get(k, str)(v) for k, v in record.items()})


def read_human_motion(path: str | Path, start_s: float | None = None, end_s: float | None = None) -> HumanMotion:
    """The clip's frames with timestamps in ``[start_s, end_s)`` (the whole clip by default).

    Seeks through the MCAP index, so a short window of a long clip is cheap.
    """
    with McapReader(path) as mcap_in:
        skeleton_record = mcap_in.metadata("crossbfm.skeleton")
        skeleton = Skeleton.from_json({k: json.loads(v) for k, v in skeleton_record.items()})
        channel = mcap_in.channel_metadata(MOTION_TOPIC)
        fps = float(channel["fps"])
        start_ns = None if start_s is None else round(start_s * 1e9)
        end_ns = None if end_s is None else round(end_s * 1e9)
        arrays = mcap_in.read_arrays(MOTION_TOPIC, start_ns, end_ns, fields=("frame", "joint_pos_w", "joint_quat_wxyz"))
    if arrays["log_time_ns"].size == 0:
        raise InputError(f"{path}: clip {channel['clip']!r} has no frames in [{start_s}, {end_s}) s")
    frames = arrays["frame"]
    num_joints = skeleton.num_joints
    return HumanMotion(
        clip=channel["clip"],
        fps=fps,
        skeleton=skeleton,
        joint_pos_w=arrays["joint_pos_w"].reshape(-1, num_joints, 3),
        joint_quat_w=arrays["joint_quat_wxyz"].reshape(-1, num_joints, 4),
        start_frame=int(frames[0]),
    )


def read_ingested_clip(
    ingest_entry: StageEntry, clip: str, start_s: float | None = None, end_s: float | None = None
) -> HumanMotion:
    """One clip of an ingest stage entry (``ctx.input("ingest")``), whole or the time range ``[start_s, end_s)``."""
    if clip not in ingest_entry.unit_names:
        raise InputError(
            f"clip {clip!r} is not in the ingest entry {ingest_entry.key[:12]}; clips: {ingest_entry.unit_names}"
        )
    metrics = ingest_entry.unit(clip)["metrics"]
    if metrics.get("skipped"):
        raise InputError(f"clip {clip!r} was skipped by ingest (on_error='skip'): {metrics.get('error')}")
    from crossbfm.stages.ingest import MOTION_FILE

    return read_human_motion(ingest_entry.unit_dir(clip) / MOTION_FILE, start_s, end_s)

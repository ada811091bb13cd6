"""The 163-d canonical encoder input: its layout, and its MCAP channel.

Layout of one frame (float32), in this order (``SCALE`` is the robot's median root height over
its own corpus, in metres, so lengths are in "robot heights" and comparable across robots):

=========  ====  ==========================================================================
slice      size  content
=========  ====  ==========================================================================
[0:24)     8x3   key-body positions relative to the root, in the root heading frame / SCALE
[24:48)    8x3   their velocities: finite difference of [0:24) x fps  [SCALE/s]
[48:56)    8     key-body presence mask (1 present, 0 absent)
[56]       1     root height above the ground / SCALE
[57:61)    4     root orientation in the heading frame (roll and pitch only), quaternion wxyz, w >= 0
[61:64)    3     root linear velocity in the heading frame / SCALE  [SCALE/s]
[64:97)    33    joint angles in the canonical slots, sign-canonicalised [rad]
[97:130)   33    joint slot velocities (finite difference x fps) [rad/s]
[130:163)  33    joint slot presence mask
=========  ====  ==========================================================================

The *heading frame* is the root frame with roll and pitch removed: origin at the root, z up,
x along the root's forward direction projected on the ground. Key bodies follow
:data:`crossbfm.robots.slots.KEY_BODIES`, slots :data:`crossbfm.robots.slots.JOINT_SLOTS`.
Absent entries are zero with mask 0. Finite differences are central (one-sided at clip ends).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crossbfm.datasets.mcap_io import Field, McapReader, McapWriter, MessageType

CANONICAL_DIM = 163
NUM_KEY_BODIES = 8
NUM_SLOTS = 33

KEY_POS = slice(0, 24)
KEY_VEL = slice(24, 48)
KEY_MASK = slice(48, 56)
ROOT_HEIGHT = slice(56, 57)
ROOT_QUAT = slice(57, 61)
ROOT_LIN_VEL = slice(61, 64)
JOINT_POS = slice(64, 97)
JOINT_VEL = slice(97, 130)
JOINT_MASK = slice(130, 163)

CANONICAL_TOPIC = "/canonical"
CANONICAL_FRAME = MessageType(
    "crossbfm.CanonicalFrame",
    (
        Field("frame", "int64", doc="frame index on the human clip's timeline"),
        Field("features", "float", repeated=True, doc="(163,) canonical encoder input, layout in crossbfm/datasets/canonical.py"),
    ),
    doc="One frame of a robot's canonical 163-d encoder input.",
)


def write_canonical(path: Path, features: np.ndarray, timestamps_ns: np.ndarray, metadata: dict[str, str]) -> None:
    """Write ``features`` (T, 163) at the human clip's timestamps, with a ``canonical`` metadata record."""
    if features.ndim != 2 or features.shape[1] != CANONICAL_DIM:
        raise ValueError(f"features must be (T, {CANONICAL_DIM}), got {features.shape}")
    with McapWriter(path) as out:
        out.add_channel(CANONICAL_TOPIC, CANONICAL_FRAME, metadata={"layout": "crossbfm.canonical.v1"})
        out.write_frames(CANONICAL_TOPIC, timestamps_ns, frame=np.arange(len(features)), features=features.astype(np.float32))
        out.add_metadata("canonical", metadata)


def read_canonical(path: Path, start_ns: int | None = None, end_ns: int | None = None) -> np.ndarray:
    """Canonical frames (T, 163) float32 of one clip x robot (optionally a ``[start_ns, end_ns)`` range)."""
    with McapReader(path) as mcap_in:
        arrays = mcap_in.read_arrays(CANONICAL_TOPIC, start_ns, end_ns, fields=("features",))
    return arrays["features"].astype(np.float32).reshape(-1, CANONICAL_DIM)


def read_canonical_metadata(path: Path) -> dict[str, str]:
    with McapReader(path) as mcap_in:
        return mcap_in.metadata("canonical")

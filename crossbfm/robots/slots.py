"""The canonical vocabulary every robot maps onto: 33 joint slots and 8 key bodies.

Joint slots (33, in this order):

* 12 leg slots, left then right: ``hip_pitch, hip_roll, hip_yaw, knee, ankle_pitch, ankle_roll``.
* 3 waist slots: ``waist_yaw, waist_roll, waist_pitch``.
* 16 arm slots, left then right: ``shoulder_pitch, shoulder_roll, shoulder_yaw, elbow,
  forearm_yaw, wrist_roll, wrist_pitch, wrist_yaw``.
* 2 head slots: ``head_yaw, head_pitch``.

A slot's angle is in radians with the Unitree G1's conventions (the source robot): zero is G1's
zero pose, and positive moves the limb the way a positive G1 joint angle does (pitch about the
body's +y, roll about +x, yaw about +z, with the robot facing +x and standing on +z). A robot
joint maps to one slot with a sign: ``slot_angle = sign * joint_angle``. The sign is -1 where the
joint's axis points the other way (OP3's mirrored legs) or where the joint sits "upside down" in
the kinematic tree (T1's waist turns the legs under a fixed trunk, so its yaw is reversed).
A robot fills the slots it has; the others are absent (the presence mask is zero).

Key bodies (8): ``{left, right} x {knee, foot, elbow, arm_tip}``; ``arm_tip`` is the wrist (the
end of the forearm), ``foot`` the ankle body.
"""

from __future__ import annotations

SIDES = ("left", "right")
LEG_SLOTS = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
WAIST_SLOTS = ("waist_yaw", "waist_roll", "waist_pitch")
ARM_SLOTS = (
    "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow",
    "forearm_yaw", "wrist_roll", "wrist_pitch", "wrist_yaw",
)
HEAD_SLOTS = ("head_yaw", "head_pitch")

JOINT_SLOTS: tuple[str, ...] = (
    tuple(f"{side}_{slot}" for side in SIDES for slot in LEG_SLOTS)
    + WAIST_SLOTS
    + tuple(f"{side}_{slot}" for side in SIDES for slot in ARM_SLOTS)
    + HEAD_SLOTS
)
"""The 33 joint slots in canonical order."""

KEY_BODIES: tuple[str, ...] = tuple(
    f"{side}_{part}" for side in SIDES for part in ("knee", "foot", "elbow", "arm_tip")
)
"""The 8 key bodies in canonical order."""

SLOT_INDEX = {slot: i for i, slot in enumerate(JOINT_SLOTS)}
KEY_BODY_INDEX = {key: i for i, key in enumerate(KEY_BODIES)}

assert len(JOINT_SLOTS) == 33 and len(KEY_BODIES) == 8


def slot_axis(slot: str) -> str | None:
    """The body axis (``"x"``, ``"y"``, ``"z"``) a slot turns about in the G1 zero pose.

    Defined for leg, waist and head slots, whose zero-pose layout all shipped robots share (legs
    straight down, trunk upright); ``None`` for arm slots, whose zero poses differ by robot
    (T-pose versus arms down), so their signs are not checked against the model.
    """
    name = slot.removeprefix("left_").removeprefix("right_")
    if name in ARM_SLOTS:
        return None
    if name in ("knee",) or name.endswith("_pitch"):
        return "y"
    if name.endswith("_roll"):
        return "x"
    return "z"

"""Check a robot config against G1's slot conventions by posing both robots (``pipeline robots check``).

Both robots are posed in the same calibration slot vectors: the neutral vector (every slot 0,
G1's zero pose) and, per slot, that slot alone at ``+amplitude`` and ``-amplitude`` (a side is
left out where it leaves either robot's joint range). A slot vector becomes joint angles through
each config's ``[joints]`` map, ``joint = sign * (slot - offset_rad)``, with the root at the
origin and unmapped joints at 0. In every pose the check compares, in the pelvis frame (the
frame of the body of the ``Hips`` IK pair: G1's root; T1's waist, below its waist joint, since
its trunk is the root):

* **limb directions**: hip -> knee, knee -> ankle, shoulder -> elbow, elbow -> wrist (hip and
  shoulder are the ``LeftUpLeg`` / ``LeftArm`` IK points, the others the key bodies); angle
  between the robot's and G1's unit vectors. A constant offset (a pi/2 elbow) shows here, in
  the neutral pose already;
* **key-body turns**: the rotation of each key body from the neutral pose, as a rotation vector
  (``log(R(v) R(0)^T)``); difference from G1's. A flipped sign turns the limb the other way
  (a difference of twice the amplitude).

A slot's error is the worst of these over its limb (the side's leg or arm; the waist: every
limb) in its three poses. A slot fails above ``tolerance_rad``; the fix is found by trying, slot
by slot, a flipped sign and offsets of +-pi/2 and pi, and keeping (greedily) the change that
removes the most failures. Slots G1 lacks (head, forearm yaw) and slots whose motion reaches no
key body (a wrist beyond the arm tip) are reported as not checked.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from crossbfm.robots.config import JointSlot, RobotConfig, load_robot
from crossbfm.robots.model import RobotModel, compile_robot
from crossbfm.robots.slots import JOINT_SLOTS, KEY_BODIES, SLOT_INDEX
from crossbfm.rotations import matrix_to_rotvec

REFERENCE_ROBOT = "g1"
CALIBRATION_AMPLITUDE_RAD = 0.6
TOLERANCE_RAD = 0.6
_CANDIDATE_OFFSETS = (0.0, math.pi / 2, -math.pi / 2, math.pi)
_MOVES_RAD = 0.05
"""A key body whose turn or limb direction changes less than this in G1 is not moved by the slot."""

Status = Literal["ok", "fail", "approximate", "not checked"]
_SEGMENTS = tuple(
    (f"{side}_{a}", f"{side}_{b}")
    for side in ("left", "right")
    for a, b in (("hip", "knee"), ("knee", "foot"), ("shoulder", "elbow"), ("elbow", "arm_tip"))
)
"""Limb segments (from point, to point): thigh, shin, upper arm, forearm of each side."""
_LIMBS = ("left_leg", "right_leg", "left_arm", "right_arm")
_IK_POINT = {"hip": ("LeftUpLeg", "RightUpLeg"), "shoulder": ("LeftArm", "RightArm")}


@dataclass(frozen=True)
class SlotCheck:
    """One slot of the checked robot.

    Attributes:
        error_rad: Worst limb-direction or key-body-turn difference from G1 over the slot's
            calibration poses (``nan`` when not checked).
        fix: The ``[joints]`` line that makes the slot pass, for a failed slot where one is found.
    """

    slot: str
    joint: str
    status: Status
    error_rad: float
    note: str = ""
    fix: str | None = None


@dataclass(frozen=True)
class RobotCheck:
    robot: str
    source: str
    bodies: int
    joints: int
    slots: tuple[SlotCheck, ...]
    warnings: tuple[str, ...]

    @property
    def failures(self) -> tuple[SlotCheck, ...]:
        return tuple(s for s in self.slots if s.status == "fail")


def _limb_of(slot: str) -> tuple[str, ...]:
    """The limbs whose directions and key bodies a slot moves."""
    side = "left" if slot.startswith("left_") else "right" if slot.startswith("right_") else None
    if side is None:  # waist (head slots are never checked)
        return _LIMBS
    name = slot.removeprefix(f"{side}_")
    return (f"{side}_{'leg' if name.startswith(('hip', 'knee', 'ankle')) else 'arm'}",)


def _limb_of_point(point: str) -> str:
    side, part = point.split("_", 1)
    return f"{side}_{'leg' if part in ('hip', 'knee', 'foot') else 'arm'}"


def _feature_limb(feature: str) -> str:
    """``"direction left_hip->left_knee"`` / ``"turn left_knee"`` -> ``"left_leg"``."""
    return _limb_of_point(feature.split(" ", 1)[1].split("->")[0])


class _Poser:
    """Poses one robot in slot vectors and measures its limb directions and key-body rotations."""

    def __init__(self, robot: RobotModel, joint_slots: Sequence[JointSlot]) -> None:
        import mujoco

        self.robot = robot
        self.data = mujoco.MjData(robot.model)
        humans = [p.human for p in robot.config.ik_pairs]
        self.pelvis = int(robot.ik_body_ids[humans.index("Hips")]) if "Hips" in humans else robot.root_body_id
        self.points: dict[str, tuple[int, np.ndarray]] = {}
        for k, key in enumerate(KEY_BODIES):
            if robot.key_present[k]:
                self.points[key] = (int(robot.key_body_ids[k]), robot.key_offsets_m[k])
        for part, (left, right) in _IK_POINT.items():
            for side, human in (("left", left), ("right", right)):
                if human in humans:
                    i = humans.index(human)
                    self.points[f"{side}_{part}"] = (int(robot.ik_body_ids[i]), robot.ik_offsets_m[i])
        self.set_slots(joint_slots)

    def set_slots(self, joint_slots: Sequence[JointSlot]) -> None:
        names = list(self.robot.joint_names)
        self.mapped = {
            SLOT_INDEX[js.slot]: (int(self.robot.joint_qpos_adr[names.index(js.joint)]), names.index(js.joint), js)
            for js in joint_slots
        }

    def reaches(self, slot: str, angle_rad: float) -> bool:
        """Whether the joint of ``slot`` can take the slot angle (within its range)."""
        if SLOT_INDEX[slot] not in self.mapped:
            return False
        _, j, js = self.mapped[SLOT_INDEX[slot]]
        angle = js.sign * (angle_rad - js.offset_rad)
        low, high = self.robot.joint_range_rad[j]
        return not self.robot.joint_limited[j] or low - 1e-9 <= angle <= high + 1e-9

    def measure(self, slots: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """({segment: unit direction (3,)}, {key body: rotation matrix (3, 3)}) in the pelvis frame."""
        import mujoco

        model, data = self.robot.model, self.data
        qpos = model.qpos0.copy()
        root_adr = model.jnt_qposadr[model.body_jntadr[self.robot.root_body_id]]
        qpos[root_adr : root_adr + 7] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        for s, (adr, _, js) in self.mapped.items():
            qpos[adr] = js.sign * (slots[s] - js.offset_rad)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        root_rot = data.xmat[self.pelvis].reshape(3, 3)
        root_pos = data.xpos[self.pelvis]

        def point(name: str) -> np.ndarray:
            body, offset = self.points[name]
            return root_rot.T @ (data.xpos[body] + data.xmat[body].reshape(3, 3) @ offset - root_pos)

        directions = {}
        for a, b in _SEGMENTS:
            if a in self.points and b in self.points:
                d = point(b) - point(a)
                directions[f"{a}->{b}"] = d / max(np.linalg.norm(d), 1e-9)
        rotations = {
            key: root_rot.T @ data.xmat[body].reshape(3, 3) for key, (body, _) in self.points.items() if key in KEY_BODIES
        }
        return directions, rotations


def _features(poser: _Poser, slots: np.ndarray, neutral_rot: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Limb directions (unit vectors) and key-body turns from the neutral pose (rotation vectors [rad])."""
    directions, rotations = poser.measure(slots)
    keys = list(rotations)
    turns = matrix_to_rotvec(np.stack([rotations[k] @ neutral_rot[k].T for k in keys])) if keys else []
    return {f"direction {k}": v for k, v in directions.items()} | {f"turn {k}": t for k, t in zip(keys, turns, strict=True)}


def _difference(name: str, a: np.ndarray, b: np.ndarray) -> float:
    if name.startswith("direction"):
        return float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
    return float(np.linalg.norm(a - b))


class _Comparison:
    """G1's and the robot's features over every slot's calibration poses."""

    def __init__(self, reference: RobotModel, robot: RobotModel, amplitude_rad: float) -> None:
        self.reference = _Poser(reference, reference.config.joint_slots)
        self.robot = _Poser(robot, robot.config.joint_slots)
        self.amplitude = amplitude_rad
        self.reference_slots = {js.slot for js in reference.config.joint_slots}
        self._reference_neutral = self.reference.measure(np.zeros(len(JOINT_SLOTS)))[1]
        self._reference_features: dict[bytes, dict[str, np.ndarray]] = {}

    def reference_features(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        key = slots.tobytes()
        if key not in self._reference_features:
            self._reference_features[key] = _features(self.reference, slots, self._reference_neutral)
        return self._reference_features[key]

    def poses(self, slot: str) -> list[np.ndarray]:
        poses = [np.zeros(len(JOINT_SLOTS))]
        for angle in (self.amplitude, -self.amplitude):
            if self.reference.reaches(slot, angle) and self.robot.reaches(slot, angle):
                v = np.zeros(len(JOINT_SLOTS))
                v[SLOT_INDEX[slot]] = angle
                poses.append(v)
        return poses

    def slot_error(self, slot: str) -> tuple[float, str, bool]:
        """(worst difference [rad], the feature and pose it was in, whether the slot moves a key body in G1)."""
        limbs = _limb_of(slot)
        zero = np.zeros(len(JOINT_SLOTS))
        neutral = self.robot.measure(zero)[1]
        worst, where, moves = 0.0, "", False
        reference_zero = self.reference_features(zero)
        for v in self.poses(slot):
            ref = self.reference_features(v)
            got = _features(self.robot, v, neutral)
            pose = "neutral" if not v.any() else f"{slot} = {v[SLOT_INDEX[slot]]:+.2f} rad"
            for name in ref.keys() & got.keys():
                if _feature_limb(name) not in limbs:
                    continue
                if v.any() and _difference(name, ref[name], reference_zero[name]) > _MOVES_RAD:
                    moves = True
                error = _difference(name, ref[name], got[name])
                if error > worst:
                    worst, where = error, f"{name} at {pose}"
        return worst, where, moves


def _candidates(slot: str, current: dict[str, JointSlot], failing: set[str]) -> list[dict[str, JointSlot]]:
    """Changes of one failing slot's map, simplest first: its sign; swapping joints with another
    failing slot of its limb (a yaw joint declared as pitch); its offset; sign and offset."""
    js = current[slot]
    out = [{slot: dataclasses.replace(js, sign=-js.sign)}]
    for other in sorted(failing - {slot}):
        if _limb_of(other) == _limb_of(slot):
            mate = current[other]
            for sign in (1, -1):
                out.append({
                    slot: dataclasses.replace(mate, slot=slot, sign=sign * mate.sign),
                    other: dataclasses.replace(js, slot=other, sign=sign * js.sign),
                })
    for sign in (js.sign, -js.sign):
        for delta in _CANDIDATE_OFFSETS[1:]:
            offset = math.remainder(js.offset_rad + delta, 2 * math.pi)
            out.append({slot: dataclasses.replace(js, sign=sign, offset_rad=round(offset, 4))})
    return out


def _line(js: JointSlot) -> str:
    """The ``[joints]`` line of a slot map."""
    offset = f", {js.offset_rad:.4f}" if js.offset_rad else ""
    return f'{js.joint} = ["{js.slot}", {js.sign}{offset}]'


def check_robot(
    config: RobotConfig | str,
    *,
    amplitude_rad: float = CALIBRATION_AMPLITUDE_RAD,
    tolerance_rad: float = TOLERANCE_RAD,
) -> RobotCheck:
    """Compile ``config`` (raising :class:`ConfigError` on names the model lacks, as every stage
    does) and compare every slot with G1's (see the module docstring)."""
    if isinstance(config, str):
        config = load_robot(config)
    robot = compile_robot(config)
    reference_config = load_robot(REFERENCE_ROBOT)
    same = (reference_config.sha256, reference_config.resolved_model_path) == (config.sha256, config.resolved_model_path)
    reference = robot if same else compile_robot(reference_config)
    comparison = _Comparison(reference, robot, amplitude_rad)
    slots = {js.slot: js for js in config.joint_slots}

    def errors(current: dict[str, JointSlot], limbs: set[str] | None = None) -> dict[str, tuple[float, str, bool]]:
        """Each slot's (error, where, moves); only the slots of ``limbs`` (and the waist) if given."""
        comparison.robot.set_slots(list(current.values()))
        return {
            s: comparison.slot_error(s)
            for s in current
            if s in comparison.reference_slots and (limbs is None or set(_limb_of(s)) & limbs)
        }

    approximate = dict(config.approximate_slots)

    def failing_of(result: dict[str, tuple[float, str, bool]]) -> set[str]:
        return {s for s, (e, _, moves) in result.items() if moves and e > tolerance_rad and s not in approximate}

    current = dict(slots)
    initial = errors(current)
    failing = failing_of(initial)
    fixes: dict[str, JointSlot] = {}
    result = dict(initial)
    while failing:  # greedy repair: the change of one failing slot that removes the most failures
        best = None
        for s in sorted(failing):
            for rank, change in enumerate(_candidates(s, current, failing)):
                limbs = {limb for t in change for limb in _limb_of(t)}
                trial = result | errors(current | change, limbs)
                still = failing_of(trial)
                score = (len(still), rank, sum(e for e, _, _ in trial.values()))
                if best is None or score < best[0]:
                    best = (score, change, trial, still)
        if best is None or best[0][0] >= len(failing):
            break
        _, change, result, failing = best
        current |= change
        fixes |= change
    final = result
    checks = []
    for js in config.joint_slots:
        if js.slot not in comparison.reference_slots:
            checks.append(SlotCheck(js.slot, js.joint, "not checked", math.nan, f"{REFERENCE_ROBOT} has no {js.slot} slot"))
            continue
        error, where, moves = initial[js.slot]
        if not moves:
            checks.append(SlotCheck(js.slot, js.joint, "not checked", math.nan, "moves no key body or limb direction"))
        elif js.slot in fixes:
            checks.append(SlotCheck(js.slot, js.joint, "fail", error, where, _line(fixes[js.slot])))
        elif error <= tolerance_rad:
            checks.append(SlotCheck(js.slot, js.joint, "ok", error))
        elif js.slot in approximate:
            checks.append(SlotCheck(js.slot, js.joint, "approximate", error, approximate[js.slot]))
        elif final[js.slot][0] <= tolerance_rad:
            checks.append(SlotCheck(js.slot, js.joint, "ok", error, f"{where}; passes once the fixes above are made"))
        else:
            note = f"{where}; no sign or offset change of one slot fixes it"
            checks.append(SlotCheck(js.slot, js.joint, "fail", error, note))
    without = [robot.model.body(b).name for b in robot.collision.bodies_without_collision]
    warnings = []
    if without:
        warnings.append(
            f"bodies without collision geoms (their visual geoms stand in for ground metrics): {', '.join(without)}"
        )
    return RobotCheck(
        config.name, str(config.source), robot.model.nbody - 1, len(robot.joint_names), tuple(checks), tuple(warnings)
    )

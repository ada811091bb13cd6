"""MuJoCo's forward kinematics of body and geom poses, compiled over every frame of a motion.

``mj_kinematics`` places every body and geom of a model, and besides the poses a measure reads
(body origins and rotation matrices, geom origins and rotation matrices) it writes the bodies'
inertial frames, every joint's anchor and axis, and the sites; the frame loop of
:mod:`crossbfm.robots.mujoco_frames` then copies each field out of the ``MjData``. Here one numba
loop computes the four pose arrays alone, straight into the arrays of every frame, with the same
floating-point operations in the same order as MuJoCo's kinematics: body by body, parent to child,
the body's offset from its parent, each joint's rotation or translation about its anchor, the
quaternion normalised, the rotation matrix from it; then each geom from its body (or its body's
inertial frame) and its own offset. Compiled without fast-math flags (no fused multiply-adds, no
reassociation), the numbers are MuJoCo's bit for bit.

That is checked, not assumed: :meth:`KinematicTree.of_model` compares the poses of random
configurations with ``mj_kinematics`` bit for bit and gives ``None`` (the callers then run MuJoCo's
kinematics) where any differs, as another MuJoCo version could make them, or where the model has
what the loop does not place (mocap bodies). The check caught one such difference while this was
written: MuJoCo 3.11 places a body rotated about an off-origin joint at the anchor less the rotated
joint offset, not at its origin moved by their difference (the same number, rounded otherwise;
the shipped robots' joints sit at their body origins, where the two agree).

The retarget's post-IK pass (:func:`crossbfm.retarget.poses.measure_frames`) on the benchmark's
retargeted clips, the two kinematics alternating in one process (best of 9, 2-core machine):
G1 12.99 -> 10.06 µs a frame (1.29x), T1 7.80 -> 7.04 (1.11x), N1 5.32 -> 4.42 (1.20x), with the
same measures bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property

import numba
import numpy as np

_MINVAL = 1e-15
"""MuJoCo's ``mjMINVAL``: a quaternion within it of unit norm is left as it is."""

# MuJoCo's joint types and frame shortcuts (``mjtJoint``, ``mjtSameFrame``)
_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3
_SAME_NONE, _SAME_BODY, _SAME_INERTIA, _SAME_BODYROT, _SAME_INERTIAROT = 0, 1, 2, 3, 4

_CHECKED_CONFIGURATIONS = 64
"""Random configurations :meth:`KinematicTree.of_model` compares with ``mj_kinematics``."""

_COMPILE = {"cache": True, "_nrt": False}

POSE_FIELDS = ("xpos", "xmat", "geom_xpos", "geom_xmat")
"""The ``MjData`` fields of the arrays :meth:`KinematicTree.poses` gives, in its order (and
:class:`~crossbfm.retarget.poses.ClipPoses`')."""


@dataclass(frozen=True, eq=False)
class KinematicTree:
    """What places the bodies and geoms of one compiled ``mujoco.MjModel``: its arrays, by MuJoCo's
    names, and ``inertial_frame_used`` ``(nbody,)``, the bodies whose inertial frame places a geom."""

    body_parentid: np.ndarray
    body_jntnum: np.ndarray
    body_jntadr: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    body_ipos: np.ndarray
    body_iquat: np.ndarray
    body_sameframe: np.ndarray
    jnt_type: np.ndarray
    jnt_qposadr: np.ndarray
    jnt_axis: np.ndarray
    jnt_pos: np.ndarray
    qpos0: np.ndarray
    geom_bodyid: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_sameframe: np.ndarray
    inertial_frame_used: np.ndarray

    @classmethod
    def of_model(cls, model) -> KinematicTree | None:
        """The tree of ``model``, or ``None`` where its poses would not be ``mj_kinematics``' bit for bit
        (checked on random configurations) or it has mocap bodies."""
        if model.nmocap:
            return None
        arrays = {
            f.name: np.ascontiguousarray(getattr(model, f.name)) for f in fields(cls) if f.name != "inertial_frame_used"
        }
        from_inertia = np.isin(model.geom_sameframe, (_SAME_INERTIA, _SAME_INERTIAROT))
        used = np.zeros(model.nbody, np.bool_)
        used[model.geom_bodyid[from_inertia]] = True
        tree = cls(**arrays, inertial_frame_used=used)
        return tree if tree._agrees_with_mujoco(model) else None

    def poses(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World poses of every frame of ``qpos`` ``(T, nq)``: body origins ``(T, nbody, 3)`` [m] and
        rotation matrices ``(T, nbody, 9)``, geom origins ``(T, ngeom, 3)`` [m] and rotation
        matrices ``(T, ngeom, 9)`` (``MjData``'s ``xpos``, ``xmat``, ``geom_xpos``, ``geom_xmat``)."""
        qpos = np.ascontiguousarray(qpos, dtype=np.float64)
        if qpos.ndim != 2 or qpos.shape[1] != len(self.qpos0):
            raise ValueError(f"qpos must be (T, {len(self.qpos0)}), got {qpos.shape}")
        num_frames, num_bodies, num_geoms = len(qpos), len(self.body_parentid), len(self.geom_bodyid)
        body_xpos, body_xmat = np.empty((num_frames, num_bodies, 3)), np.empty((num_frames, num_bodies, 9))
        geom_xpos, geom_xmat = np.empty((num_frames, num_geoms, 3)), np.empty((num_frames, num_geoms, 9))
        _poses_frames(
            qpos, *self._arrays, body_xpos, body_xmat,
            np.empty((num_bodies, 4)), np.empty((1, num_bodies, 3)), np.empty((1, num_bodies, 9)), geom_xpos, geom_xmat,
        )  # fmt: skip
        return body_xpos, body_xmat, geom_xpos, geom_xmat

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays in field order, as :func:`_poses_frames` takes them (gathered once, not on every call)."""
        return tuple(getattr(self, f.name) for f in fields(self))

    def _agrees_with_mujoco(self, model) -> bool:
        """Whether :meth:`poses` gives ``mj_kinematics``' poses bit for bit on ``model``'s reference
        configuration and :data:`_CHECKED_CONFIGURATIONS` random ones (un-normalised quaternions,
        joints anywhere in their ranges, a zero angle here and there)."""
        import mujoco

        from crossbfm.robots.mujoco_frames import kinematics_frames

        qpos = random_configurations(model, np.random.default_rng(0), _CHECKED_CONFIGURATIONS)
        expected = kinematics_frames(model, mujoco.MjData(model), qpos, POSE_FIELDS)
        return all(  # the bytes: a zero of the other sign counts as a difference
            ours.tobytes() == theirs.tobytes() for ours, theirs in zip(self.poses(qpos), expected.values(), strict=True)
        )


def random_configurations(model, rng: np.random.Generator, count: int) -> np.ndarray:
    """``(count + 1, nq)``: ``model.qpos0``, then ``count`` random configurations: free and ball
    quaternions of random (not unit) length, hinge and slide joints uniform in their ranges
    (``±pi`` rad or ``±1`` m where unlimited), a quarter of their values (at random) the reference value."""
    qpos = np.tile(model.qpos0, (count + 1, 1))
    for joint in range(model.njnt):
        adr, kind = model.jnt_qposadr[joint], model.jnt_type[joint]
        if kind == _FREE:
            qpos[1:, adr : adr + 3] = rng.uniform(-2.0, 2.0, (count, 3))
        if kind in (_FREE, _BALL):
            quat = adr + (3 if kind == _FREE else 0)
            qpos[1:, quat : quat + 4] = rng.normal(size=(count, 4)) * rng.uniform(0.5, 2.0, (count, 1))
            continue
        low, high = (
            model.jnt_range[joint] if model.jnt_limited[joint] else ((-np.pi, np.pi) if kind == _HINGE else (-1.0, 1.0))
        )
        values = rng.uniform(low, high, count)
        qpos[1:, adr] = np.where(rng.random(count) < 0.25, model.qpos0[adr], values)
    return qpos


@numba.njit(inline="always", **_COMPILE)
def _mul_quat(a0, a1, a2, a3, b0, b1, b2, b3):  # pragma: no cover (compiled)
    """Quaternion product ``a * b`` (``wxyz``), MuJoCo's ``mju_mulQuat``."""
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


@numba.njit(inline="always", **_COMPILE)
def _rotate_by_quat(v0, v1, v2, q0, q1, q2, q3):  # pragma: no cover (compiled)
    """``v`` rotated by unit quaternion ``q``, MuJoCo's ``mju_rotVecQuat`` (a zero vector and the
    identity are passed through exactly)."""
    if v0 == 0 and v1 == 0 and v2 == 0:
        return 0.0, 0.0, 0.0
    if q0 == 1 and q1 == 0 and q2 == 0 and q3 == 0:
        return v0, v1, v2
    t0 = q0 * v0 + q2 * v2 - q3 * v1
    t1 = q0 * v1 + q3 * v0 - q1 * v2
    t2 = q0 * v2 + q1 * v1 - q2 * v0
    return v0 + 2 * (q2 * t2 - q3 * t1), v1 + 2 * (q3 * t0 - q1 * t2), v2 + 2 * (q1 * t1 - q2 * t0)


@numba.njit(inline="always", **_COMPILE)
def _normalized_quat(q0, q1, q2, q3):  # pragma: no cover (compiled)
    """``q`` over its norm, MuJoCo's ``mju_normalize4``: the identity below ``mjMINVAL``, ``q`` itself
    within ``mjMINVAL`` of unit norm."""
    norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if norm < _MINVAL:
        return 1.0, 0.0, 0.0, 0.0
    if abs(norm - 1) > _MINVAL:
        inverse = 1 / norm
        return q0 * inverse, q1 * inverse, q2 * inverse, q3 * inverse
    return q0, q1, q2, q3


@numba.njit(inline="always", **_COMPILE)
def _write_matrix(out, t, i, q0, q1, q2, q3):  # pragma: no cover (compiled)
    """``out[t, i]``: the row-major rotation matrix of unit quaternion ``q``, MuJoCo's ``mju_quat2Mat``."""
    if q0 == 1 and q1 == 0 and q2 == 0 and q3 == 0:
        for k in range(9):
            out[t, i, k] = 1.0 if k % 4 == 0 else 0.0
        return
    q00, q01, q02, q03 = q0 * q0, q0 * q1, q0 * q2, q0 * q3
    q11, q12, q13, q22, q23, q33 = q1 * q1, q1 * q2, q1 * q3, q2 * q2, q2 * q3, q3 * q3
    out[t, i, 0] = q00 + q11 - q22 - q33
    out[t, i, 4] = q00 - q11 + q22 - q33
    out[t, i, 8] = q00 - q11 - q22 + q33
    out[t, i, 1] = 2 * (q12 - q03)
    out[t, i, 2] = 2 * (q13 + q02)
    out[t, i, 3] = 2 * (q12 + q03)
    out[t, i, 5] = 2 * (q23 - q01)
    out[t, i, 6] = 2 * (q13 - q02)
    out[t, i, 7] = 2 * (q23 + q01)


@numba.njit(inline="always", **_COMPILE)
def _offset_in_frame(xpos, xmat, t, i, p0, p1, p2):  # pragma: no cover (compiled)
    """World position of offset ``p`` in frame ``(xpos[t, i], xmat[t, i])``: ``xmat p + xpos``."""
    return (
        xmat[t, i, 0] * p0 + xmat[t, i, 1] * p1 + xmat[t, i, 2] * p2 + xpos[t, i, 0],
        xmat[t, i, 3] * p0 + xmat[t, i, 4] * p1 + xmat[t, i, 5] * p2 + xpos[t, i, 1],
        xmat[t, i, 6] * p0 + xmat[t, i, 7] * p1 + xmat[t, i, 8] * p2 + xpos[t, i, 2],
    )


@numba.njit(**_COMPILE)
def _poses_frames(
    qpos, body_parentid, body_jntnum, body_jntadr, body_pos, body_quat, body_ipos, body_iquat, body_sameframe, jnt_type,
    jnt_qposadr, jnt_axis, jnt_pos, qpos0, geom_bodyid, geom_pos, geom_quat, geom_sameframe, inertial_frame_used, body_xpos, body_xmat,
    body_xquat, inertia_xpos, inertia_xmat, geom_xpos, geom_xmat,
):  # fmt: skip  # pragma: no cover (compiled)
    """Per frame ``t``: ``body_xpos[t]``, ``body_xmat[t]``, ``geom_xpos[t]``, ``geom_xmat[t]`` of
    ``qpos[t]`` (see :meth:`KinematicTree.poses`); ``body_xquat`` ``(nbody, 4)``, ``inertia_xpos``
    ``(1, nbody, 3)`` and ``inertia_xmat`` ``(1, nbody, 9)`` are scratch (one frame's)."""
    num_bodies = body_parentid.shape[0]
    for t in range(qpos.shape[0]):
        q = qpos[t]
        for k in range(3):
            body_xpos[t, 0, k] = 0.0
        _write_matrix(body_xmat, t, 0, 1.0, 0.0, 0.0, 0.0)
        body_xquat[0, 0], body_xquat[0, 1], body_xquat[0, 2], body_xquat[0, 3] = 1.0, 0.0, 0.0, 0.0
        for i in range(1, num_bodies):
            first = body_jntadr[i]
            if body_jntnum[i] == 1 and jnt_type[first] == _FREE:
                adr = jnt_qposadr[first]
                p0, p1, p2 = q[adr], q[adr + 1], q[adr + 2]
                c0, c1, c2, c3 = _normalized_quat(
                    q[adr + 3], q[adr + 4], q[adr + 5], q[adr + 6]
                )  # MuJoCo normalises qpos first
            else:
                parent = body_parentid[i]
                p0, p1, p2 = _offset_in_frame(
                    body_xpos, body_xmat, t, parent, body_pos[i, 0], body_pos[i, 1], body_pos[i, 2]
                )
                c0, c1, c2, c3 = _mul_quat(
                    body_xquat[parent, 0], body_xquat[parent, 1], body_xquat[parent, 2], body_xquat[parent, 3],
                    body_quat[i, 0], body_quat[i, 1], body_quat[i, 2], body_quat[i, 3],
                )  # fmt: skip
                for j in range(first, first + body_jntnum[i]):
                    adr, kind = jnt_qposadr[j], jnt_type[j]
                    if kind == _SLIDE:
                        a0, a1, a2 = _rotate_by_quat(jnt_axis[j, 0], jnt_axis[j, 1], jnt_axis[j, 2], c0, c1, c2, c3)
                        shift = q[adr] - qpos0[adr]
                        p0, p1, p2 = p0 + a0 * shift, p1 + a1 * shift, p2 + a2 * shift
                        continue
                    anchor0, anchor1, anchor2 = _rotate_by_quat(
                        jnt_pos[j, 0], jnt_pos[j, 1], jnt_pos[j, 2], c0, c1, c2, c3
                    )
                    anchor0, anchor1, anchor2 = anchor0 + p0, anchor1 + p1, anchor2 + p2
                    if kind == _BALL:
                        l0, l1, l2, l3 = _normalized_quat(q[adr], q[adr + 1], q[adr + 2], q[adr + 3])
                    else:
                        angle = q[adr] - qpos0[adr]
                        if angle == 0:
                            l0, l1, l2, l3 = 1.0, 0.0, 0.0, 0.0
                        else:
                            s = math.sin(angle * 0.5)
                            l0, l1, l2, l3 = (
                                math.cos(angle * 0.5),
                                jnt_axis[j, 0] * s,
                                jnt_axis[j, 1] * s,
                                jnt_axis[j, 2] * s,
                            )
                    c0, c1, c2, c3 = _mul_quat(c0, c1, c2, c3, l0, l1, l2, l3)
                    # the rotation is about the anchor: the origin is the anchor less the rotated joint offset
                    u0, u1, u2 = _rotate_by_quat(jnt_pos[j, 0], jnt_pos[j, 1], jnt_pos[j, 2], c0, c1, c2, c3)
                    p0, p1, p2 = anchor0 - u0, anchor1 - u1, anchor2 - u2
            c0, c1, c2, c3 = _normalized_quat(c0, c1, c2, c3)
            body_xquat[i, 0], body_xquat[i, 1], body_xquat[i, 2], body_xquat[i, 3] = c0, c1, c2, c3
            body_xpos[t, i, 0], body_xpos[t, i, 1], body_xpos[t, i, 2] = p0, p1, p2
            _write_matrix(body_xmat, t, i, c0, c1, c2, c3)
            if inertial_frame_used[i]:
                _place(
                    body_xpos, body_xmat, body_xquat, inertia_xpos, inertia_xmat, t, i, body_ipos, body_iquat, body_sameframe[i],
                    inertia_xpos, inertia_xmat, 0,
                )  # fmt: skip
        for g in range(geom_bodyid.shape[0]):
            _place(
                body_xpos, body_xmat, body_xquat, inertia_xpos, inertia_xmat, t, g, geom_pos, geom_quat, geom_sameframe[g],
                geom_xpos, geom_xmat, t, geom_bodyid[g],
            )  # fmt: skip


@numba.njit(inline="always", **_COMPILE)
def _place(
    body_xpos, body_xmat, body_xquat, inertia_xpos, inertia_xmat, t, i, pos, quat, same, out_xpos, out_xmat, out_t, body=-1
):  # fmt: skip  # pragma: no cover (compiled)
    """Frame ``i`` (offset ``pos[i]``, ``quat[i]`` in ``body``, by default body ``i``; frame shortcut
    ``same``) in frame ``t``'s world coordinates, MuJoCo's ``mj_local2Global``: into
    ``out_xpos[out_t, i]`` and ``out_xmat[out_t, i]``."""
    body = i if body < 0 else body
    if same == _SAME_BODY or same == _SAME_INERTIA:
        source_xpos, source_xmat, source_t = (
            (body_xpos, body_xmat, t) if same == _SAME_BODY else (inertia_xpos, inertia_xmat, 0)
        )
        for k in range(3):
            out_xpos[out_t, i, k] = source_xpos[source_t, body, k]
        for k in range(9):
            out_xmat[out_t, i, k] = source_xmat[source_t, body, k]
        return
    out_xpos[out_t, i, 0], out_xpos[out_t, i, 1], out_xpos[out_t, i, 2] = _offset_in_frame(
        body_xpos, body_xmat, t, body, pos[i, 0], pos[i, 1], pos[i, 2]
    )
    if same == _SAME_BODYROT or same == _SAME_INERTIAROT:
        source_xmat, source_t = (body_xmat, t) if same == _SAME_BODYROT else (inertia_xmat, 0)
        for k in range(9):
            out_xmat[out_t, i, k] = source_xmat[source_t, body, k]
        return
    c0, c1, c2, c3 = _mul_quat(
        body_xquat[body, 0], body_xquat[body, 1], body_xquat[body, 2], body_xquat[body, 3], quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
    )  # fmt: skip
    _write_matrix(out_xmat, out_t, i, c0, c1, c2, c3)

"""Vectorised rotation helpers. Quaternions are ``wxyz`` (scalar first, MuJoCo's order), unit norm.

All functions broadcast over leading dimensions: ``(..., 4)`` quaternions, ``(..., 3)`` vectors,
``(..., 3, 3)`` matrices. This is the only place quaternion component order is handled; code that
talks to an ``xyzw`` library converts with :func:`xyzw_to_wxyz` / :func:`wxyz_to_xyzw`.
"""

from __future__ import annotations

import math

import numpy as np

_AXES = {"X": 0, "Y": 1, "Z": 2}


def vector_norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis ``(..., k)`` -> ``(...)``: the same bits as
    ``np.linalg.norm(v, axis=-1)`` for real ``v`` of fewer than 8 components, whose squares numpy
    also adds in order, at 2.5-5x its speed on ``(T, k)`` and ``(T, 8, 3)`` arrays (numpy's
    reduction over a short last axis is slow)."""
    if v.shape[-1] >= 8:
        return np.linalg.norm(v, axis=-1)  # numpy sums these pairwise
    total = v[..., 0] * v[..., 0]
    for i in range(1, v.shape[-1]):
        total = total + v[..., i] * v[..., i]
    return np.sqrt(total)


def quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` (apply ``q2`` first, then ``q1``)."""
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    w = q[..., :1]
    xyz = q[..., 1:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors by the inverse of ``q`` (world -> body when ``q`` is body -> world)."""
    return quat_rotate(quat_conj(q), v)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """Pick the representative with ``w >= 0`` (q and -q are the same rotation)."""
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` [rad] about unit ``axis`` (..., 3)."""
    half = 0.5 * np.asarray(angle)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_from_euler(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (..., 3) in the given axis ``order`` (e.g. ``"ZYX"``), as in BVH.

    BVH channels ``Zrotation Yrotation Xrotation`` mean ``R = Rz(a0) @ Ry(a1) @ Rx(a2)``.
    """
    if len(order) != 3 or any(a not in _AXES for a in order):
        raise ValueError(f"Euler order must be three of X/Y/Z, got {order!r}")
    eye = np.eye(3)
    result = None
    for i, axis_name in enumerate(order):
        q = quat_from_axis_angle(eye[_AXES[axis_name]], angles_rad[..., i])
        result = q if result is None else quat_mul(result, q)
    return result


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices (..., 3, 3); numerically robust branch choice."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = np.stack(
        [
            np.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    diag = np.stack([trace, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Heading angle [rad] about world Z of body frames ``q`` (angle of the body x axis in XY)."""
    forward_w = quat_rotate(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), q.shape[:-1] + (3,)))
    return np.arctan2(forward_w[..., 1], forward_w[..., 0])


def heading_quat(q: np.ndarray) -> np.ndarray:
    """Yaw-only quaternion with the heading of ``q`` (roll and pitch removed)."""
    yaw = quat_yaw(q)
    return quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)


def quat_to_tangent_normal(q: np.ndarray) -> np.ndarray:
    """6D rotation features (..., 6): the rotated x axis (tangent) then z axis (normal)."""
    m = quat_to_matrix(q)
    return np.concatenate([m[..., :, 0], m[..., :, 2]], axis=-1)


def quat_angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle [rad] of the relative rotation; q and -q count as equal."""
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, -1.0, 1.0))


def quat_to_angular_velocity(q: np.ndarray, dt_s: float) -> np.ndarray:
    """World-frame angular velocity [rad/s] (T, 3) from a quaternion sequence (T, 4), central differences."""
    q = quat_canonical(q).copy()
    # make the sequence sign-continuous before differencing
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    sign = np.cumprod(np.where(np.concatenate([[False], flips]), -1.0, 1.0))
    q = q * sign[:, None]
    dq = np.gradient(q, dt_s, axis=0)
    omega = 2.0 * quat_mul(dq, quat_conj(q))
    return omega[..., 1:]


def quat_difference_rotvec(quat_a: np.ndarray, quat_b: np.ndarray) -> np.ndarray:
    """Rotation vectors [rad] ``r`` with ``quat_b * quat(r) = quat_a``, for unit quaternions:
    MuJoCo's ``mju_subQuat`` with its operations in its order, so the same bits (angle in
    ``[-pi, pi]``; axis x where the rotation is null)."""
    w, x, y, z = np.moveaxis(quat_mul(quat_conj(quat_b), quat_a), -1, 0)
    sin_half = np.sqrt(x * x + y * y + z * z)
    null = sin_half < 1e-15  # MuJoCo's mjMINVAL
    inverse = 1 / np.where(null, 1.0, sin_half)
    axis = np.stack([np.where(null, 1.0, x * inverse), np.where(null, 0.0, y * inverse), np.where(null, 0.0, z * inverse)], axis=-1)
    from crossbfm.libm import atan2  # the C library's, which MuJoCo calls (imports numba: only where it is used)

    angle = 2 * atan2(sin_half, w)
    angle = np.where(angle > math.pi, angle - 2 * math.pi, angle)
    return axis * angle[..., None]


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, fraction: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``q0`` to ``q1`` (..., 4) at ``fraction`` in [0, 1] (...,).

    Takes the short way (``q1`` is flipped when ``q0 . q1 < 0``); falls back to normalised linear
    interpolation where the two rotations nearly coincide.
    """
    fraction = np.asarray(fraction, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    nearly_equal = sin_theta < 1e-6
    safe_sin = np.where(nearly_equal, 1.0, sin_theta)
    w0 = np.where(nearly_equal, 1.0 - fraction, np.sin((1.0 - fraction) * theta) / safe_sin)
    w1 = np.where(nearly_equal, fraction, np.sin(fraction * theta) / safe_sin)
    return quat_normalize(w0 * q0 + w1 * q1)


def matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] (axis * angle, angle in [0, pi)) of rotation matrices (..., 3, 3).

    Uses the skew part and the trace (no branch on the quaternion), so it is cheap enough for an
    IK inner loop; accurate for every angle short of exactly pi.
    """
    skew = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin_angle = np.linalg.norm(skew, axis=-1, keepdims=True)
    cos_angle = 0.5 * (m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0)[..., None]
    angle = np.arctan2(sin_angle, cos_angle)
    scale = np.where(sin_angle > 1e-12, angle / np.maximum(sin_angle, 1e-12), 1.0)
    return skew * scale


# Component planes: a quaternion array held as its w, x, y, z arrays (each ``(...)``, often one
# contiguous ``(T,)`` row per joint) rather than one ``(..., 4)`` array. Whole-clip kinematics run on
# planes: every operation reads and writes contiguous memory, with no stacking. The arithmetic is
# term for term that of quat_mul / quat_rotate, so results are bit-identical to them.

# Hamilton product by components: output k = sum of sign * p[i] * q[j] over these (sign, i, j).
_HAMILTON_TERMS = (
    ((1, 0, 0), (-1, 1, 1), (-1, 2, 2), (-1, 3, 3)),
    ((1, 0, 1), (1, 1, 0), (1, 2, 3), (-1, 3, 2)),
    ((1, 0, 2), (-1, 1, 3), (1, 2, 0), (1, 3, 1)),
    ((1, 0, 3), (1, 1, 2), (-1, 2, 1), (1, 3, 0)),
)


def quat_mul_planes(p: list, q: list, out: list | None = None) -> list:
    """``quat_mul`` on lists of 4 component planes, where ``None`` is an exactly-zero component.

    With ``out`` (4 preallocated planes, none of them aliasing ``p`` or ``q``) the result is
    written there; a component with no term (both factors' parts zero) stays ``None``.
    """
    result = []
    for k, terms in enumerate(_HAMILTON_TERMS):
        acc = None
        for sign, i, j in terms:
            if p[i] is None or q[j] is None:
                continue
            if acc is None:
                acc = np.multiply(p[i], q[j], out=None if out is None else out[k])
                if sign < 0:
                    np.negative(acc, out=acc)
            elif sign > 0:
                acc += p[i] * q[j]
            else:
                acc -= p[i] * q[j]
        result.append(acc)
    return result


def _cross_planes(a: list, b: list) -> list:
    """``np.cross`` on 3 component planes (the same products and differences)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def quat_rotate_planes(q: list, v: list) -> list:
    """``quat_rotate`` on planes: 4 quaternion planes rotate 3 vector planes (or scalars)."""
    xyz = q[1:]
    t = [2.0 * c for c in _cross_planes(xyz, v)]
    return [v_i + q[0] * t_i + c_i for v_i, t_i, c_i in zip(v, t, _cross_planes(xyz, t), strict=True)]


def quat_planes_from_intrinsic_axes(angles_rad: np.ndarray, axes: np.ndarray) -> list:
    """Planes (4 arrays ``(...)``) of intrinsic rotations by ``angles_rad[i]`` about unit ``axes[i]`` (k, 3).

    ``angles_rad`` is ``(k, ...)``: one plane of angles per axis. ``R = R(axes[0], a0) @ R(axes[1], a1)
    @ ...`` -- BVH channel order, with the axes already expressed in the target frame. Zero axis
    components are skipped, so coordinate axes (the usual case) cost a few multiplies per element.
    A component that is exactly zero for every element is ``None``.
    """
    axes = np.asarray(axes, dtype=np.float64)
    half = 0.5 * np.asarray(angles_rad, dtype=np.float64)
    cos, sin = np.cos(half), np.sin(half)
    q = None
    for i, axis in enumerate(axes):
        factor = [cos[i]] + [sin[i] * a if a != 0.0 else None for a in axis]
        q = factor if q is None else quat_mul_planes(q, factor)
    return q


def quat_from_intrinsic_axes(angles_rad: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of intrinsic rotations by ``angles_rad[..., i]`` about unit ``axes[i]`` (k, 3).

    :func:`quat_planes_from_intrinsic_axes` with the angle axis last and the components stacked.
    """
    q = quat_planes_from_intrinsic_axes(np.moveaxis(np.asarray(angles_rad, dtype=np.float64), -1, 0), axes)
    return np.stack([np.zeros_like(q[0]) if c is None else c for c in q], axis=-1)

"""quat_from_intrinsic_axes against quat_from_euler / chained axis-angle products."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.rotations import (
    quat_from_axis_angle,
    quat_from_euler,
    quat_from_intrinsic_axes,
    quat_mul,
    quat_planes_from_intrinsic_axes,
)


@pytest.mark.parametrize("order", ["ZYX", "XYZ", "YXZ", "ZXZ"])
def test_matches_quat_from_euler(order: str):
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(50, 7, 3))
    axes = np.eye(3)[["XYZ".index(a) for a in order]]
    assert np.allclose(quat_from_intrinsic_axes(angles, axes), quat_from_euler(angles, order), atol=1e-12)


def test_signed_and_general_axes_and_lengths():
    rng = np.random.default_rng(1)
    for axes in (np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), rng.normal(size=(4, 3)), np.array([[0, 0, 1.0]])):
        axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        angles = rng.uniform(-3, 3, size=(20, axes.shape[0]))
        expected = quat_from_axis_angle(axes[0], angles[:, 0])
        for i in range(1, axes.shape[0]):
            expected = quat_mul(expected, quat_from_axis_angle(axes[i], angles[:, i]))
        assert np.allclose(quat_from_intrinsic_axes(angles, axes), expected, atol=1e-12)


def test_planes_are_the_bits_of_the_stacked_products():
    """quat_planes_from_intrinsic_axes (angle axis first, planes out) = the chained quat_mul of axis-angles."""
    rng = np.random.default_rng(2)
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # LAFAN1's Z, Y, X in the Z-up world
    angles = rng.uniform(-np.pi, np.pi, size=(3, 5, 301))
    planes = quat_planes_from_intrinsic_axes(angles, axes)
    half = 0.5 * angles
    factors = [
        np.stack([np.cos(h), *(np.sin(h)[..., None] * a).transpose(2, 0, 1)], -1)
        for h, a in zip(half, axes, strict=True)
    ]
    expected = quat_mul(quat_mul(factors[0], factors[1]), factors[2])
    assert np.allclose(np.stack(planes, -1), expected, atol=1e-15)

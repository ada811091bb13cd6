"""vector_norm: numpy's Euclidean norm over the last axis, bit for bit, without its slow short-axis reduction."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.rotations import vector_norm


@pytest.mark.parametrize("components", [1, 2, 3, 4, 7, 8, 11])
def test_the_same_bits_as_numpy(components):
    rng = np.random.default_rng(components)
    for shape in [(500, components), (60, 8, components)]:
        # magnitudes from 1e-150 to 1e150, so squares that round, underflow to subnormals or overflow
        values = rng.standard_normal(shape) * 10.0 ** rng.integers(-150, 150, shape)
        for array in (values, values[..., ::-1], np.asfortranarray(values)):
            assert np.array_equal(vector_norm(array), np.linalg.norm(array, axis=-1))


def test_nan_and_infinity_come_through():
    array = np.array([[np.nan, 1.0, 2.0], [np.inf, 1.0, 2.0], [3.0, 4.0, 0.0]])
    assert np.array_equal(vector_norm(array), np.linalg.norm(array, axis=-1), equal_nan=True)
    assert vector_norm(array)[2] == 5.0

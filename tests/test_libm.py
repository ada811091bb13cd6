"""crossbfm.libm: the C library's math over arrays, bit for bit."""

from __future__ import annotations

import math

import numpy as np

from crossbfm.libm import atan2


def test_atan2_is_the_c_librarys_bit_for_bit():
    rng = np.random.default_rng(5)
    # MuJoCo's use (sine of a half angle >= 0 against a cosine near 1), then anything, then the edges
    y = np.concatenate([rng.uniform(0, 1e-3, 50_000), rng.normal(size=50_000) * 10.0 ** rng.uniform(-300, 300, 50_000), [0.0, -0.0, 1.0, -1.0, np.inf, -np.inf]])
    x = np.concatenate([1 - rng.uniform(0, 1e-6, 50_000), rng.normal(size=50_000) * 10.0 ** rng.uniform(-300, 300, 50_000), [-0.0, 0.0, -np.inf, np.inf, 1.0, np.inf]])
    expected = np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist(), strict=True)])
    got = atan2(y, x)
    np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64))  # the same bits, signed zeros included


def test_atan2_keeps_and_broadcasts_shapes():
    y, x = np.linspace(-1, 1, 6).reshape(2, 3), np.array([0.5, -0.5, 2.0])
    got = atan2(y, x)
    assert got.shape == (2, 3)
    np.testing.assert_array_equal(got, [[math.atan2(a, b) for a, b in zip(row, x, strict=True)] for row in y])

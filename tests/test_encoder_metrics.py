"""Alignment / agreement tables and the random-latent baseline."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.encoder import latent_metrics, mean_cosine
from crossbfm.encoder.metrics import cosine_by_window_position


def sphere(rng, n):
    x = rng.normal(size=(n, 256))
    return 16 * x / np.linalg.norm(x, axis=1, keepdims=True)


def test_perfect_opposite_and_unrelated_predictions():
    rng = np.random.default_rng(0)
    labels = sphere(rng, 500)
    tables = latent_metrics({"a": labels, "b": -labels, "c": sphere(rng, 500)}, labels, seed=0)
    assert tables["alignment"]["a"] == 1.0 and tables["alignment"]["b"] == -1.0
    assert abs(tables["alignment"]["c"]) < 0.05
    assert tables["agreement"]["a|b"] == -1.0 and set(tables["agreement"]) == {"a|b", "a|c", "b|c"}


def test_random_baseline_keeps_the_label_distribution():
    rng = np.random.default_rng(1)
    # labels concentrated around one direction: chance alignment is high, not 0
    mean = np.zeros(256)
    mean[0] = 12.0
    raw = mean + rng.normal(size=(2000, 256))
    labels = 16 * raw / np.linalg.norm(raw, axis=1, keepdims=True)
    tables = latent_metrics({"a": labels, "b": labels}, labels, seed=3)
    expected = mean_cosine(labels[rng.permutation(2000)], labels)
    assert abs(tables["alignment_random"]["a"] - expected) < 0.02 and expected > 0.2
    assert abs(tables["agreement_random"]["a|b"] - expected) < 0.02
    assert tables["alignment_random"] == latent_metrics({"a": labels, "b": labels}, labels, seed=3)["alignment_random"]
    assert mean_cosine(labels, 3 * labels) == 1.0


def test_cosine_by_window_position_counts_from_each_clip_start():
    rng = np.random.default_rng(2)
    labels = sphere(rng, 50)  # two clips of 30 and 20 frames
    predictions = labels.copy()
    predictions[[0, 10, 20, 30, 40]] *= -1  # window starts (context 10) of both clips are wrong
    by_position = cosine_by_window_position(predictions, labels, [30, 20], 10)
    assert by_position.shape == (10,)
    np.testing.assert_allclose(by_position, [-1.0] + [1.0] * 9, atol=1e-12)
    with pytest.raises(ValueError, match="do not cover every position"):
        cosine_by_window_position(labels[:5], labels[:5], [5], 10)

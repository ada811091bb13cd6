"""Per-robot feature distributions and quantile transport between robots.

Reward prompting needs "the same task" on robots of different sizes: an arm-tip height band that
is natural for the G1 is not for the 0.5 m OP3. The align stage records, per robot, quantiles of
a few key-body features over its corpus; :func:`quantile_transport` maps a threshold ``θ`` of the
source robot S to robot r by matching ranks, ``θ_r = Φ_r⁻¹(Φ_S(θ))``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

QUANTILE_LEVELS = np.linspace(0.0, 1.0, 101)
"""Levels at which distributions are stored (every percentile, min and max included)."""

FEATURES_M = ("root_height_m", "left_knee_height_m", "right_knee_height_m", "left_arm_tip_height_m", "right_arm_tip_height_m")
"""World heights above the ground [m], the features reward tasks threshold on."""


def height_features(root_pos_w: np.ndarray, key_body_pos_w: np.ndarray, key_body_present: np.ndarray) -> dict[str, np.ndarray]:
    """``{feature: (T,) values}`` for :data:`FEATURES_M` (absent key bodies are left out)."""
    from crossbfm.robots.slots import KEY_BODY_INDEX

    features = {"root_height_m": root_pos_w[:, 2]}
    for name in FEATURES_M[1:]:
        body = name.removesuffix("_height_m")
        index = KEY_BODY_INDEX[body]
        if key_body_present[index]:
            features[name] = key_body_pos_w[:, index, 2]
    return features


def quantiles(values: np.ndarray) -> list[float]:
    """Values at :data:`QUANTILE_LEVELS` (linear interpolation)."""
    return np.quantile(np.asarray(values, dtype=np.float64), QUANTILE_LEVELS).round(6).tolist()


def quantile_transport(theta: np.ndarray | float, source_quantiles: np.ndarray, target_quantiles: np.ndarray) -> np.ndarray:
    """``Φ_r⁻¹(Φ_S(θ))``: the target value with the same rank as ``θ`` has on the source.

    Both quantile arrays are at :data:`QUANTILE_LEVELS`; values beyond the source's range map to
    the target's extremes. Ties in the source quantiles (flat regions) use their mean level.
    """
    source = np.asarray(source_quantiles, dtype=np.float64)
    target = np.asarray(target_quantiles, dtype=np.float64)
    unique_source, inverse = np.unique(source, return_inverse=True)
    levels = np.bincount(inverse, weights=QUANTILE_LEVELS) / np.bincount(inverse)
    rank = np.interp(theta, unique_source, levels)
    return np.interp(rank, QUANTILE_LEVELS, target)


def summarize(per_robot: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, list[float]]]:
    """``{robot: {feature: quantiles}}`` from concatenated per-robot values."""
    return {robot: {name: quantiles(v) for name, v in sorted(features.items())} for robot, features in sorted(per_robot.items())}

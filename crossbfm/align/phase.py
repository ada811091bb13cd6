"""Phase scan: the frame offset between two sequences that maximises their mean cosine."""

from __future__ import annotations

import numpy as np


def mean_cosine(a: np.ndarray, b: np.ndarray, eps: float = 1e-8) -> float:
    """Mean over rows of cos(a_t, b_t); ``a`` and ``b`` are (T, D)."""
    num = np.sum(a * b, axis=-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + eps
    return float(np.mean(num / den))


def phase_scan(a: np.ndarray, b: np.ndarray, max_offset: int) -> tuple[int, float, dict[int, float]]:
    """Best offset δ in ``[-max_offset, max_offset]`` pairing ``a[t]`` with ``b[t + δ]``.

    Args:
        a, b: (T, D) sequences on one nominal timeline (e.g. predicted and label latents).
        max_offset: Largest shift tried [frames]; the overlap must keep at least one frame.

    Returns:
        ``(best δ, mean cosine at δ, {δ: mean cosine})``. A positive δ means ``b`` runs δ frames
        behind ``a`` (``a[t]`` matches ``b[t + δ]``). Ties go to the smallest ``|δ|``.
    """
    if a.shape != b.shape:
        raise ValueError(f"phase_scan needs equal shapes, got {a.shape} and {b.shape}")
    length = a.shape[0]
    scores = {}
    for delta in range(-max_offset, max_offset + 1):
        if abs(delta) >= length:
            continue
        if delta >= 0:
            scores[delta] = mean_cosine(a[: length - delta], b[delta:])
        else:
            scores[delta] = mean_cosine(a[-delta:], b[: length + delta])
    best = max(scores, key=lambda d: (round(scores[d], 9), -abs(d)))
    return best, scores[best], scores

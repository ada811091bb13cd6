"""Phase scan: the frame offset between two sequences that maximises their mean cosine.

:func:`phase_scan` scans one pair of sequences; :func:`phase_scan_clips` scans a corpus of clips
both ways: one offset for the whole corpus (the overlap-weighted mean of the clips' curves) and
each clip's own offset, with the cosine after back-shifting every clip by its own offset.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def mean_cosine(a: np.ndarray, b: np.ndarray, eps: float = 1e-8) -> float:
    """Mean over rows of cos(a_t, b_t) in float64; ``a`` and ``b`` are (T, D)."""
    a64, b64 = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    num = np.sum(a64 * b64, axis=-1)
    den = np.linalg.norm(a64, axis=-1) * np.linalg.norm(b64, axis=-1) + eps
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
    best = _best(scores)
    return best, scores[best], scores


@dataclass(frozen=True)
class CorpusPhase:
    """The phase of a corpus of clips, scanned globally and clip by clip (offsets in frames)."""

    offset_global: int
    """The one offset maximising the overlap-weighted mean cosine over all clips."""
    cosine_global: float
    """That mean cosine, every clip back-shifted by :attr:`offset_global`."""
    clip_offsets: tuple[int, ...]
    """Each clip's own best offset (clip order)."""
    clip_cosines: tuple[float, ...]
    """Each clip's mean cosine at its own offset."""
    cosine_per_clip: float
    """Mean cosine over every frame pair once each clip is back-shifted by its own offset
    (the clips' cosines weighted by their overlaps ``T - |δ|``)."""


def phase_scan_clips(a: Sequence[np.ndarray], b: Sequence[np.ndarray], max_offset: int) -> CorpusPhase:
    """Scan the phase of clips ``a[i]`` against ``b[i]`` (each pair (T_i, D)) globally and per clip.

    The global curve is the mean of the clips' curves weighted by their overlaps ``T_i - |δ|``; ties
    go to the smallest ``|δ|`` as in :func:`phase_scan`.
    """
    if len(a) != len(b) or not len(a):
        raise ValueError(
            f"phase_scan_clips needs as many clips on both sides (at least one), got {len(a)} and {len(b)}"
        )
    totals: dict[int, float] = {}
    weights: dict[int, int] = {}
    offsets, cosines, overlaps = [], [], []
    for x, y in zip(a, b, strict=True):
        best, cosine, scores = phase_scan(x, y, max_offset)
        offsets.append(best)
        cosines.append(cosine)
        overlaps.append(len(x) - abs(best))
        for delta, score in scores.items():
            overlap = len(x) - abs(delta)
            totals[delta] = totals.get(delta, 0.0) + score * overlap
            weights[delta] = weights.get(delta, 0) + overlap
    curve = {delta: totals[delta] / weights[delta] for delta in totals}
    best = _best(curve)
    return CorpusPhase(
        offset_global=best,
        cosine_global=curve[best],
        clip_offsets=tuple(offsets),
        clip_cosines=tuple(cosines),
        cosine_per_clip=float(np.dot(cosines, overlaps) / np.sum(overlaps)),
    )


def _best(scores: dict[int, float]) -> int:
    return max(scores, key=lambda d: (round(scores[d], 9), -abs(d)))

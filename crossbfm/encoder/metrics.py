"""Policy-free quality of an encoder on held-out clips.

* alignment[robot]: mean cosine between the robot's predicted latent and the G1 label z*, over
  every frame of the validation clips.
* agreement[a|b]: mean cosine between robots a's and b's predictions on the same frame.
* cosine by window position: alignment of the frames at index ``t mod C`` of their clip, where a
  restarting encoder begins a new context every ``C`` frames (flat for a sliding one).
* the same figures for the random-latent baseline, a predictor that ignores its input and outputs
  the label of a uniformly drawn validation frame (seeded): it keeps the label distribution, so
  its alignment is the chance level of that distribution rather than the 0 of isotropic noise.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np

from crossbfm.encoder.dataset import EncoderCorpus
from crossbfm.encoder.model import CrossEmbodimentEncoder
from crossbfm.encoder.streaming import encode_sequence


def row_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N,)`` float64 ``cos(a_i, b_i)``; ``a``, ``b`` are ``(N, d)``."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    dots = np.einsum("nd,nd->n", a64, b64)
    return dots / np.maximum(np.linalg.norm(a64, axis=1) * np.linalg.norm(b64, axis=1), 1e-12)


def mean_cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over rows of ``cos(a_i, b_i)``; ``a``, ``b`` are ``(N, d)``."""
    return float(np.mean(row_cosines(a, b)))


def pair_name(a: str, b: str) -> str:
    """Key of a robot pair in the agreement tables."""
    return f"{a}|{b}"


def predict_clips(
    model: CrossEmbodimentEncoder,
    corpus: EncoderCorpus,
    clips: Sequence[str],
    robots: Sequence[str],
    *,
    context_frames: int,
) -> dict[str, np.ndarray]:
    """Predictions per robot over the given clips, concatenated in clip order: ``(N, 256)``."""
    return {
        robot: np.concatenate(
            [encode_sequence(model, corpus.features[robot][clip], context_frames=context_frames) for clip in clips]
        )
        for robot in robots
    }


def cosine_by_window_position(
    predictions: np.ndarray, labels: np.ndarray, clip_frames: Sequence[int], context_frames: int
) -> np.ndarray:
    """``(context_frames,)`` mean cosine to the labels of the frames at each index ``t mod context_frames``.

    ``predictions`` and ``labels`` are ``(N, d)``, clips concatenated in order with the lengths
    ``clip_frames`` (as :func:`predict_clips` returns them); ``t`` counts from each clip's start.
    """
    if sum(clip_frames) != len(predictions) or len(predictions) != len(labels):
        raise ValueError(f"{len(predictions)} predictions, {len(labels)} labels, clips of {sum(clip_frames)} frames")
    cosine = row_cosines(predictions, labels)
    position = np.concatenate([np.arange(n) % context_frames for n in clip_frames])
    counts = np.bincount(position, minlength=context_frames)
    if not counts.all():
        raise ValueError(f"clips of {list(clip_frames)} frames do not cover every position of {context_frames}")
    return np.bincount(position, weights=cosine, minlength=context_frames) / counts


def latent_metrics(
    predictions: Mapping[str, np.ndarray], labels: np.ndarray, *, seed: int
) -> dict[str, dict[str, float]]:
    """Alignment and agreement tables from predictions ``{robot: (N, 256)}`` and labels ``(N, 256)``.

    Returns ``{"alignment", "agreement", "alignment_random", "agreement_random"}``, each a
    ``{name: mean cosine}`` table (robots, or ``a|b`` pairs in sorted order).
    """
    robots = sorted(predictions)
    rng = np.random.default_rng([seed, 7])
    draws = {robot: labels[rng.integers(0, len(labels), len(labels))] for robot in robots}
    pairs = list(itertools.combinations(robots, 2))
    return {
        "alignment": {r: mean_cosine(predictions[r], labels) for r in robots},
        "agreement": {pair_name(a, b): mean_cosine(predictions[a], predictions[b]) for a, b in pairs},
        "alignment_random": {r: mean_cosine(draws[r], labels) for r in robots},
        "agreement_random": {pair_name(a, b): mean_cosine(draws[a], draws[b]) for a, b in pairs},
    }


def evaluate_encoder(
    model: CrossEmbodimentEncoder,
    corpus: EncoderCorpus,
    robots: Sequence[str],
    *,
    context_frames: int,
    seed: int,
    clips: Sequence[str] | None = None,
) -> dict[str, dict[str, float]]:
    """:func:`latent_metrics` on whole clips (default: the validation clips) for ``robots``."""
    clips = corpus.validation_clips if clips is None else tuple(clips)
    if not clips:
        raise ValueError("no clips to evaluate on (the ingest split has no validation clips)")
    predictions = predict_clips(model, corpus, clips, robots, context_frames=context_frames)
    labels = np.concatenate([corpus.labels[clip] for clip in clips])
    return latent_metrics(predictions, labels, seed=seed)


def summarise(tables: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """Means of each table (``alignment_mean``, ...), skipping empty ones (one robot has no pairs)."""
    return {f"{name}_mean": float(np.mean(list(t.values()))) for name, t in tables.items() if t}

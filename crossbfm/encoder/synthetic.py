"""A corpus with known structure, for tests and benchmarks of the encoder (no real data needed).

Each clip is a smooth hidden trajectory ``s_t`` (sums of sinusoids, ``(T, state_dim)``). The G1
label is ``z*_t = 16 * normalize(tanh(A s_t))``. Robot ``r`` observes ``s_t`` through its own
linear map on its own subset of the 163 canonical columns, plus Gaussian noise; the columns it
lacks are zero, like missing joint slots. So one encoder must undo a different map per robot,
telling robots apart by which columns they fill, and an encoder that ignores its input scores
the chance level.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crossbfm.datasets.canonical import CANONICAL_DIM
from crossbfm.encoder.dataset import EncoderCorpus
from crossbfm.encoder.model import LATENT_DIM


def synthetic_corpus(
    robots: Sequence[str] = ("robot_a", "robot_b", "robot_c"),
    *,
    train_clips: int = 4,
    validation_clips: int = 2,
    frames: int = 320,
    state_dim: int = 8,
    noise_std: float = 0.05,
    fps_hz: float = 30.0,
    seed: int = 0,
) -> EncoderCorpus:
    """Build the corpus; ``frames`` per clip (varied by up to 25 % so clip lengths differ)."""
    rng = np.random.default_rng(seed)
    label_map = rng.normal(size=(state_dim, LATENT_DIM)) / np.sqrt(state_dim)
    names = [f"clip{i:02d}" for i in range(train_clips + validation_clips)]
    trajectories = {}
    for name in names:
        length = int(frames * rng.uniform(0.75, 1.0))
        time_s = np.arange(length)[:, None] / fps_hz
        frequency_hz = rng.uniform(0.1, 1.0, size=(1, state_dim))
        phase = rng.uniform(0, 2 * np.pi, size=(1, state_dim))
        trajectories[name] = np.sin(2 * np.pi * frequency_hz * time_s + phase)
    labels = {}
    for name, s in trajectories.items():
        y = np.tanh(s @ label_map)
        labels[name] = (np.sqrt(LATENT_DIM) * y / np.linalg.norm(y, axis=1, keepdims=True)).astype(np.float32)
    features: dict[str, dict[str, np.ndarray]] = {}
    for robot in robots:
        columns = np.sort(rng.choice(CANONICAL_DIM, size=int(CANONICAL_DIM * rng.uniform(0.5, 0.8)), replace=False))
        observe = rng.normal(size=(state_dim, len(columns)))
        features[robot] = {}
        for name, s in trajectories.items():
            x = np.zeros((len(s), CANONICAL_DIM), np.float32)
            x[:, columns] = s @ observe + noise_std * rng.normal(size=(len(s), len(columns)))
            features[robot][name] = x
    return EncoderCorpus(
        features=features,
        labels=labels,
        train_clips=tuple(names[:train_clips]),
        validation_clips=tuple(names[train_clips:]),
    )

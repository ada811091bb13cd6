"""Held-out evaluation of the latent generator: distribution checks of generated streams.

For every held-out clip whose mode the model knows, three streams of ``frames`` latents are
generated (autoregressively, no history to start from, no motion: the "prompt by behaviour
alone" use):

* ``conditional``: with the clip's mode;
* ``unconditional`` baseline: every condition NULL;
* ``shuffled`` baseline: with another clip's mode (the held-out modes rotated by one), scored
  against the clip's own mode.

Each set is scored against the real held-out latents of the clip's mode: the mean over generated
frames of the cosine to the nearest real frame of that mode (``nn_cosine``), the mean
frame-to-frame cosine (``smoothness``; real held-out clips give the reference), and the accuracy
with which a small probe trained on real training latents recovers the clip's mode from each
generated frame (``probe_accuracy``; real held-out frames give its ceiling).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from crossbfm.flow.dataset import FlowCorpus
from crossbfm.flow.model import VelocityField
from crossbfm.flow.sampling import StreamRequest, generate_streams

STREAM_SETS = ("conditional", "unconditional", "shuffled")


def unit_rows(latents: np.ndarray) -> np.ndarray:
    """Rows scaled to unit norm (float64)."""
    latents = np.asarray(latents, np.float64)
    return latents / np.maximum(np.linalg.norm(latents, axis=-1, keepdims=True), 1e-12)


def nearest_cosine(generated: np.ndarray, real: np.ndarray) -> float:
    """Mean over generated frames ``(N, d)`` of the cosine to the nearest real frame ``(M, d)``."""
    return float((unit_rows(generated) @ unit_rows(real).T).max(axis=1).mean())


def smoothness(streams: Sequence[np.ndarray]) -> float:
    """Mean cosine between consecutive frames over every stream ``(T, d)``."""
    cosines = [np.einsum("td,td->t", unit_rows(s[1:]), unit_rows(s[:-1])) for s in streams]
    return float(np.concatenate(cosines).mean())


@dataclass(frozen=True)
class ModeProbe:
    """A linear softmax classifier of a latent's mode, trained on real latents."""

    weight: torch.Tensor  # (modes, d)
    bias: torch.Tensor  # (modes,)

    @classmethod
    def fit(cls, latents: np.ndarray, labels: np.ndarray, modes: int, *, seed: int, steps: int = 300) -> ModeProbe:
        """Full-batch Adam on cross-entropy over unit-norm latents ``(N, d)`` with labels ``(N,)``."""
        torch.manual_seed(seed)
        x = torch.from_numpy(unit_rows(latents).astype(np.float32))
        y = torch.from_numpy(np.asarray(labels, np.int64))
        layer = torch.nn.Linear(x.shape[1], modes)
        optimizer = torch.optim.Adam(layer.parameters(), lr=0.05)
        for _ in range(steps):
            loss = F.cross_entropy(layer(x), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return cls(layer.weight.detach(), layer.bias.detach())

    def predict(self, latents: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(unit_rows(latents).astype(np.float32))
        return (x @ self.weight.T + self.bias).argmax(dim=1).numpy()

    def accuracy(self, latents: np.ndarray, label: int) -> float:
        return float((self.predict(latents) == label).mean())


def evaluate_generator(
    model: VelocityField,
    corpus: FlowCorpus,
    *,
    frames: int,
    steps: int,
    guidance: float,
    seed: int,
) -> dict[str, object]:
    """The distribution checks of the module docstring (empty without held-out clips of a known mode)."""
    modes = model.config.modes
    held_out = [c for c in corpus.validation_clips if corpus.mode_of(c) is not None]
    train = [c for c in corpus.train_clips if corpus.mode_of(c) is not None]
    if not held_out or len(modes) < 2:
        return {}
    probe = ModeProbe.fit(
        np.concatenate([corpus.latents[c] for c in train]),
        np.concatenate([np.full(len(corpus.latents[c]), modes.index(corpus.mode_of(c))) for c in train]),
        len(modes),
        seed=seed,
    )
    clip_modes = [corpus.mode_of(c) for c in held_out]
    shuffled_modes = shuffled(clip_modes)
    requests = {
        "conditional": [StreamRequest(mode=m) for m in clip_modes],
        "unconditional": [StreamRequest() for _ in clip_modes],
        "shuffled": [StreamRequest(mode=m) for m in shuffled_modes],
    }
    everything = [r for name in STREAM_SETS for r in requests[name]]
    generated = generate_streams(model, everything, frames, seed=seed, steps=steps, guidance=guidance)
    streams = {name: generated[i * len(held_out) : (i + 1) * len(held_out)] for i, name in enumerate(STREAM_SETS)}
    real_by_mode: dict[str, np.ndarray] = {}
    for clip, mode in zip(held_out, clip_modes, strict=True):
        real_by_mode[mode] = np.concatenate(
            [real_by_mode.get(mode, np.zeros((0, model.config.latent_dim))), corpus.latents[clip]]
        )
    results: dict[str, object] = {
        "held_out_clips": len(held_out),
        "stream_frames": frames,
        "real": {
            "smoothness": smoothness([corpus.latents[c] for c in held_out]),
            "probe_accuracy": _mean(
                probe.accuracy(corpus.latents[c], modes.index(m)) for c, m in zip(held_out, clip_modes, strict=True)
            ),
        },
    }
    for name in STREAM_SETS:
        results[name] = {
            "nn_cosine": _mean(
                nearest_cosine(s, real_by_mode[m]) for s, m in zip(streams[name], clip_modes, strict=True)
            ),
            "smoothness": smoothness(list(streams[name])),
            "probe_accuracy": _mean(
                probe.accuracy(s, modes.index(m)) for s, m in zip(streams[name], clip_modes, strict=True)
            ),
        }
    results["per_mode_nn_cosine"] = _per_mode(streams["conditional"], clip_modes, real_by_mode)
    return results


def shuffled(modes: Sequence[str]) -> list[str]:
    """``modes`` rotated by the shift (1 .. n-1) that leaves the fewest entries on their own mode."""
    rotations = [list(modes[k:]) + list(modes[:k]) for k in range(1, len(modes))] or [list(modes)]
    return min(rotations, key=lambda r: sum(a == b for a, b in zip(modes, r, strict=True)))


def _mean(values) -> float:
    values = list(values)
    return float(np.mean(values))


def _per_mode(streams: np.ndarray, clip_modes: Sequence[str], real: Mapping[str, np.ndarray]) -> dict[str, float]:
    by_mode: dict[str, list[float]] = {}
    for stream, mode in zip(streams, clip_modes, strict=True):
        by_mode.setdefault(mode, []).append(nearest_cosine(stream, real[mode]))
    return {mode: float(np.mean(v)) for mode, v in sorted(by_mode.items())}

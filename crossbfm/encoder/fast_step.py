"""The fast streaming step: one compiled call (numba) per frame, over fp32 or int8 weights.

At one token per step the encoder is 18 matrix-vector products and a few hundred small
elementwise operations; called as numpy or torch operators each costs microseconds of dispatch,
and fp32 weights (13 MB at H = 256) are read from L3 at every step. :func:`encoder_step` runs the
whole step (input projection, every layer's LayerNorm -> QKV -> rotary -> cached attention ->
output -> LayerNorm -> feed-forward with exact-erf GELU, final LayerNorm, head, sphere
projection) as one compiled function over preallocated buffers and the key/value ring cache.

Weights are stored row-major ``(out, in)`` so every output is one contiguous dot product, with a
per-output-row fp32 scale: ``y_r = scale_r * (W_r . x) + b_r``. ``"fp32"`` keeps the folded weights
(scale 1); ``"int8"`` rounds each row to ``round(W_r / scale_r)`` with ``scale_r = max |W_r| / 127``
(symmetric, weight-only: activations stay fp32), a quarter of the bytes.

This module imports numba; :class:`crossbfm.encoder.StreamingEncoder` imports it only when a fast
kernel is built. Compiled code is cached on disk (``cache=True``, numba's cache directory: next
to this file or ``NUMBA_CACHE_DIR``), so the compile (seconds) is paid once per machine and
weight precision.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import numba
import numpy as np
import torch

from crossbfm.encoder.model import CrossEmbodimentEncoder
from crossbfm.encoder.streaming import _fold_norm, _FoldedLayer  # no cycle: streaming imports this module lazily

WeightPrecision = Literal["int8", "fp32"]
WEIGHT_PRECISIONS: tuple[str, ...] = get_args(WeightPrecision)
INT8_LEVELS = 127
"""Largest magnitude of a symmetric int8 weight."""

# Reassociation lets LLVM vectorise the dot products' sums; contraction fuses multiply-adds. No
# finite-math flags: a NaN input stays visible in the output.
_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}
_ROOT_HALF = np.float32(math.sqrt(0.5))


def quantised_rows(
    weight: torch.Tensor, bias: torch.Tensor, precision: WeightPrecision
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A float64 ``(out, in)`` linear map as ``(weight, scale, bias)``: weight ``(out, in)`` int8 or
    float32 (C order), scale and bias ``(out,)`` float32."""
    weight = weight.detach().double().numpy()
    bias = bias.detach().float().numpy()
    if precision == "fp32":
        return np.ascontiguousarray(weight, np.float32), np.ones(len(weight), np.float32), bias
    peak = np.abs(weight).max(axis=1)
    scale = np.where(peak > 0, peak / INT8_LEVELS, 1.0)
    levels = np.rint(weight / scale[:, None]).astype(np.int8)
    return np.ascontiguousarray(levels), scale.astype(np.float32), bias


def stacked_rows(maps: list[tuple[torch.Tensor, torch.Tensor]], precision: WeightPrecision) -> tuple[np.ndarray, ...]:
    """Same-shape linear maps (one per layer) as ``(weight (L, out, in), scale (L, out), bias (L, out))``."""
    return tuple(np.stack(parts) for parts in zip(*(quantised_rows(w, b, precision) for w, b in maps), strict=True))


class FastStep:
    """The streaming step as one compiled call, with a ``(layers, 2, streams, heads,
    context_frames, head_dim)`` float32 key/value cache (CPU, fp32 or int8 weights).

    Takes the layers as :class:`_FoldedLayer` gives them (LayerNorm affine folded into the next
    map, query scale folded, rotary pairs interleaved); the final LayerNorm is folded into the
    head the same way.

    Determinism: one compiled build gives byte-identical latents for the same frames (in a
    process, and in every process that loads it from numba's cache). The sums are vectorised
    (``reassoc``), and the code that the process compiling the kernel runs (numba's JIT) and
    the code it caches round them differently: that first process's latents differ from later
    ones by up to about 1e-6 (on ``|z| = 16``, measured); another CPU may round differently too.
    """

    def __init__(
        self,
        model: CrossEmbodimentEncoder,
        layers: list[_FoldedLayer],
        context_frames: int,
        streams: int,
        precision: WeightPrecision,
    ) -> None:
        if precision not in WEIGHT_PRECISIONS:
            raise ValueError(f"fast kernel weights={precision!r} not in {WEIGHT_PRECISIONS}")
        cfg = model.config
        self.precision = precision
        self._maps = tuple(
            array
            for name in ("qkv", "out", "ff1", "ff2")
            for array in stacked_rows([getattr(layer, name) for layer in layers], precision)
        )
        self._epsilons = np.array([layer.eps for layer in layers] + [model.output_norm.eps], np.float32)
        self._input = quantised_rows(model.input_proj.weight, model.input_proj.bias, precision)
        self._head = quantised_rows(*_fold_norm(model.output_norm, model.head), precision)
        if cfg.slides:
            self._positions = np.zeros((1, cfg.hidden), np.float32)
        else:  # the sinusoidal table of a restarting encoder, added to the input projection
            self._positions = np.ascontiguousarray(model.positional_encoding[:context_frames].numpy(), np.float32)
        self._no_rotation = np.ones(cfg.head_dim // 2, np.complex64)
        self._cache = np.zeros((cfg.layers, 2, streams, cfg.heads, context_frames, cfg.head_dim), np.float32)
        self._hidden = np.zeros((streams, cfg.hidden), np.float32)
        self._normed = np.zeros((streams, cfg.hidden), np.float32)
        self._qkv = np.zeros((streams, 3 * cfg.hidden), np.float32)
        self._mixed = np.zeros((streams, cfg.hidden), np.float32)
        self._inner = np.zeros((streams, cfg.ff_multiplier * cfg.hidden), np.float32)
        self._scores = np.zeros(context_frames, np.float32)
        self._radius, self._sphere_eps = np.float32(cfg.radius), np.float32(cfg.sphere_eps)
        self._streams, self._input_dim, self._latent_dim = streams, cfg.input_dim, cfg.latent_dim

    def __call__(
        self, frame: np.ndarray | torch.Tensor, slot: int, keys: int, rotation: np.ndarray | None
    ) -> np.ndarray:
        frame = frame.numpy() if isinstance(frame, torch.Tensor) else frame
        x = np.ascontiguousarray(frame, np.float32).reshape(self._streams, self._input_dim)
        latents = np.empty((self._streams, self._latent_dim), np.float32)
        position = 0 if rotation is not None else slot
        encoder_step(
            x, *self._input, self._positions[position], *self._maps, *self._head, self._epsilons,
            self._no_rotation if rotation is None else rotation, rotation is not None,
            self._cache, slot, keys, self._radius, self._sphere_eps,
            self._hidden, self._normed, self._qkv, self._mixed, self._inner, self._scores, latents,
        )  # fmt: skip
        return latents


@numba.njit(cache=True, fastmath=_FASTMATH)
def _affine(x, weight, scale, bias, out, accumulate):
    """``out[s] (+)= scale * (weight @ x[s]) + bias`` for every stream ``s``; ``weight`` ``(out, in)``."""
    streams, width = x.shape
    for row in range(weight.shape[0]):
        for s in range(streams):
            total = np.float32(0.0)
            for i in range(width):
                total += np.float32(weight[row, i]) * x[s, i]
            value = total * scale[row] + bias[row]
            out[s, row] = out[s, row] + value if accumulate else value


@numba.njit(cache=True, fastmath=_FASTMATH)
def _normalise(x, eps, out):
    """LayerNorm without affine over the last axis of ``(S, H)`` (biased variance, as torch)."""
    streams, width = x.shape
    count = np.float32(width)
    for s in range(streams):
        mean = np.float32(0.0)
        for i in range(width):
            mean += x[s, i]
        mean /= count
        spread = np.float32(0.0)
        for i in range(width):
            spread += (x[s, i] - mean) * (x[s, i] - mean)
        inverse = np.float32(1.0) / np.sqrt(spread / count + eps)
        for i in range(width):
            out[s, i] = (x[s, i] - mean) * inverse


@numba.njit(cache=True, fastmath=_FASTMATH)
def _attend(qkv, cache, slot, keys, rotation, rotate, scores, out):
    """Rotate this frame's queries and keys, write its key and value at ``slot`` of the layer's
    ``(2, S, heads, C, head_dim)`` cache, and mix the first ``keys`` cached values into ``out`` ``(S, H)``."""
    _, streams, heads, _, head_dim = cache.shape
    width = heads * head_dim
    for s in range(streams):
        if rotate:  # pairs (2j, 2j + 1) of every head of the queries and the keys
            for part in range(2):
                for pair in range(width // 2):
                    turn = rotation[pair % (head_dim // 2)]
                    first, second = qkv[s, part * width + 2 * pair], qkv[s, part * width + 2 * pair + 1]
                    qkv[s, part * width + 2 * pair] = first * turn.real - second * turn.imag
                    qkv[s, part * width + 2 * pair + 1] = first * turn.imag + second * turn.real
        for h in range(heads):
            for i in range(head_dim):
                cache[0, s, h, slot, i] = qkv[s, width + h * head_dim + i]
                cache[1, s, h, slot, i] = qkv[s, 2 * width + h * head_dim + i]
            peak = np.float32(-np.inf)
            for key in range(keys):
                score = np.float32(0.0)
                for i in range(head_dim):
                    score += qkv[s, h * head_dim + i] * cache[0, s, h, key, i]
                scores[key] = score
                peak = max(peak, score)
            total = np.float32(0.0)
            for key in range(keys):
                scores[key] = math.exp(scores[key] - peak)
                total += scores[key]
            for i in range(head_dim):
                out[s, h * head_dim + i] = 0.0
            for key in range(keys):
                weight = scores[key] / total
                for i in range(head_dim):
                    out[s, h * head_dim + i] += weight * cache[1, s, h, key, i]


@numba.njit(cache=True, fastmath=_FASTMATH)
def encoder_step(
    x, input_w, input_s, input_b, position, qkv_w, qkv_s, qkv_b, out_w, out_s, out_b, ff1_w, ff1_s, ff1_b,
    ff2_w, ff2_s, ff2_b, head_w, head_s, head_b, epsilons, rotation, rotate, cache, slot, keys, radius,
    sphere_eps, hidden, normed, qkv, mixed, inner, scores, latents,
):  # fmt: skip
    """One frame ``x`` ``(S, 163)`` of every stream -> ``latents`` ``(S, 256)``; the cache gains the
    frame's keys and values at ``slot`` and attention reads its first ``keys`` slots."""
    streams = x.shape[0]
    _affine(x, input_w, input_s, input_b, hidden, False)
    for s in range(streams):
        for i in range(hidden.shape[1]):
            hidden[s, i] += position[i]
    for layer in range(qkv_w.shape[0]):
        _normalise(hidden, epsilons[layer], normed)
        _affine(normed, qkv_w[layer], qkv_s[layer], qkv_b[layer], qkv, False)
        _attend(qkv, cache[layer], slot, keys, rotation, rotate, scores, mixed)
        _affine(mixed, out_w[layer], out_s[layer], out_b[layer], hidden, True)
        _normalise(hidden, epsilons[layer], normed)
        _affine(normed, ff1_w[layer], ff1_s[layer], ff1_b[layer], inner, False)
        for s in range(streams):  # exact GELU: u (1 + erf(u / sqrt 2)) / 2
            for i in range(inner.shape[1]):
                u = inner[s, i]
                inner[s, i] = np.float32(0.5) * u * (np.float32(1.0) + math.erf(u * _ROOT_HALF))
        _affine(inner, ff2_w[layer], ff2_s[layer], ff2_b[layer], hidden, True)
    _normalise(hidden, epsilons[-1], normed)
    _affine(normed, head_w, head_s, head_b, latents, False)
    for s in range(streams):
        length = np.float32(0.0)
        for i in range(latents.shape[1]):
            length += latents[s, i] * latents[s, i]
        factor = radius / max(np.sqrt(length), sphere_eps)
        for i in range(latents.shape[1]):
            latents[s, i] *= factor

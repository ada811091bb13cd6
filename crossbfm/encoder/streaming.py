"""Inference over whole clips and one frame at a time.

Two context policies, chosen by the encoder's configuration (:attr:`EncoderConfig.slides`):

* sliding (causal rotary encoders, the default): every frame attends, in every layer, to the
  ``context_frames`` frames ending at it, wherever it lies in the clip; there is no reset. A
  frame's latent depends on the ``layers * (context_frames - 1)`` frames before it, so
  :func:`encode_sequence` cuts a clip into blocks of output frames, each preceded by that much
  history, and :class:`StreamingEncoder` keeps a ring buffer of ``context_frames`` rotated keys
  and values per layer.
* restarting (absolute positions, bidirectional encoders): the clip is cut into consecutive
  chunks of ``context_frames`` frames, each encoded from position 0, and the stream clears its
  cache at every chunk boundary (the first frame of a chunk sees no history).

Either way :class:`StreamingEncoder` reproduces :func:`encode_sequence` frame by frame: one step
costs one token through the trunk plus attention over at most ``context_frames`` cached keys.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch.nn import functional as F

from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig, EncoderLayer, rotary_frequencies

OUTPUT_BLOCK_CONTEXTS = 8
"""Sliding inference: output frames per block, in units of ``context_frames``."""


def _check_context(model: CrossEmbodimentEncoder, context_frames: int) -> None:
    if context_frames <= 0:
        raise ValueError(f"context_frames={context_frames} must be positive")
    if model.config.positions == "absolute" and context_frames > model.config.max_len:
        raise ValueError(f"context_frames={context_frames} exceeds max_len={model.config.max_len}")


@torch.inference_mode()
def encode_sequence(
    model: CrossEmbodimentEncoder,
    features: np.ndarray,
    *,
    context_frames: int,
    chunk_batch: int = 64,
) -> np.ndarray:
    """Latents of one clip: ``(T, 163)`` -> ``(T, 256)`` float32 with ``context_frames`` of history.

    ``chunk_batch`` bounds the frames that go through the model at once (``chunk_batch *
    context_frames``); it changes speed and memory, not the result.
    """
    _check_context(model, context_frames)
    model.eval()
    if model.config.slides:
        return _encode_sliding(model, features, context_frames, chunk_batch)
    device = next(model.parameters()).device
    frames = len(features)
    chunks = -(-frames // context_frames)
    padded = np.zeros((chunks * context_frames, features.shape[1]), np.float32)
    padded[:frames] = features
    windows = torch.from_numpy(padded.reshape(chunks, context_frames, -1))
    valid = (torch.arange(chunks * context_frames) < frames).reshape(chunks, context_frames)
    out = [
        model(windows[i : i + chunk_batch].to(device), valid[i : i + chunk_batch].to(device)).cpu()
        for i in range(0, chunks, chunk_batch)
    ]
    return torch.cat(out).reshape(chunks * context_frames, -1)[:frames].numpy()


def _encode_sliding(
    model: CrossEmbodimentEncoder, features: np.ndarray, context_frames: int, chunk_batch: int
) -> np.ndarray:
    """Blocks of output frames, each with the history its receptive field needs, padded at the end."""
    device = next(model.parameters()).device
    frames = len(features)
    history = model.config.layers * (context_frames - 1)
    block = OUTPUT_BLOCK_CONTEXTS * context_frames
    length = history + block
    per_pass = max(1, chunk_batch * context_frames // length)
    starts = list(range(0, frames, block))
    out = np.zeros((frames, model.config.latent_dim), np.float32)
    for first in range(0, len(starts), per_pass):
        group = starts[first : first + per_pass]
        windows = np.zeros((len(group), length, features.shape[1]), np.float32)
        spans = []
        for row, start in enumerate(group):
            begin, stop = max(0, start - history), min(frames, start + block)
            windows[row, : stop - begin] = features[begin:stop]
            spans.append((start, stop, start - begin))
        latents = model(torch.from_numpy(windows).to(device), attention_window=context_frames).cpu().numpy()
        for row, (start, stop, skip) in enumerate(spans):
            out[start:stop] = latents[row, skip : skip + stop - start]
    return out


class StreamingEncoder:
    """Feed canonical frames one at a time (for ``streams`` robots at once), get ``z_t`` each step.

    Two kernels run the same rearranged layers (:class:`_FoldedLayer`), both deterministic (the
    same frames give byte-identical latents; for the fast kernel, per compiled build: see
    :class:`crossbfm.encoder.fast_step.FastStep`):

    * ``fast=False``: torch, on the model's device and dtype; equal to :func:`encode_sequence`
      with the same ``context_frames`` on the same history.
    * ``fast=True`` (CPU, fp32 models): the whole step as one compiled numba call on one core
      (:mod:`crossbfm.encoder.fast_step`), with ``weights="int8"`` (default: per-output-row
      scaled int8 weights, a quarter of fp32's bytes; per-frame cosine to the torch kernel
      about 0.9999, alignment within 1e-4 on the default workspace) or ``weights="fp32"``
      (within about 1e-5 of the torch kernel, float32 rounding). Activations, the cache and the
      latents are float32 either way. The first build on a machine compiles the kernel
      (seconds) into numba's on-disk cache.

    Only causal encoders can stream.
    """

    def __init__(
        self,
        model: CrossEmbodimentEncoder,
        *,
        context_frames: int,
        streams: int = 1,
        fast: bool = False,
        weights: Literal["int8", "fp32"] = "int8",
    ) -> None:
        if not model.config.causal:
            raise ValueError("a bidirectional encoder cannot stream; train with causal=True")
        _check_context(model, context_frames)
        parameter = next(model.parameters())
        if fast and (parameter.device.type != "cpu" or parameter.dtype != torch.float32):
            raise ValueError(
                f"fast=True needs an fp32 model on the CPU (this one is {parameter.dtype} on {parameter.device})"
            )
        if not fast and weights != "int8":
            raise ValueError(f"weights={weights!r} selects the fast kernel's precision; it needs fast=True")
        self.model = model.eval()
        self.context_frames = context_frames
        self.streams = streams
        self.fast = fast
        layers = [_FoldedLayer(layer, model.config) for layer in model.layers]
        if fast:
            from crossbfm.encoder.fast_step import FastStep  # imports numba

            self._kernel = FastStep(model, layers, context_frames, streams, weights)
        else:
            self._kernel = _TorchStep(model, layers, context_frames, streams)
        self._frequencies = rotary_frequencies(model.config.head_dim).numpy()  # float64 [rad / frame]
        self.frames_seen = 0

    def reset(self) -> None:
        """Forget the history (a new clip)."""
        self.frames_seen = 0

    def step(self, frame: np.ndarray | torch.Tensor) -> np.ndarray:
        """One frame ``(streams, 163)`` (or ``(163,)`` with one stream) -> latents ``(streams, 256)``."""
        if self.model.config.slides:
            slot, keys = self.frames_seen % self.context_frames, min(self.frames_seen + 1, self.context_frames)
            # e^{i * angle} of each rotary pair, the angle formed in float64 (exact for any stream length)
            rotation = np.exp(1j * (self.frames_seen * self._frequencies)).astype(np.complex64)
        else:  # restart the context every context_frames frames
            slot = keys = self.frames_seen % self.context_frames
            keys += 1
            rotation = None
        latents = self._kernel(frame, slot, keys, rotation)
        self.frames_seen += 1
        return latents


class _FoldedLayer:
    """One :class:`EncoderLayer` rearranged for a one-token step (the same function of its input),
    as float64 ``(weight, bias)`` pairs.

    * Each LayerNorm's scale and shift are folded into the linear map after it (the step's
      LayerNorms have no affine part).
    * The attention scale ``1 / sqrt(head_dim)`` is folded into the query rows.
    * The query and key rows of each head are reordered so that rotary pair ``j`` (channels ``j``
      and ``j + head_dim / 2``) lies in channels ``2j, 2j + 1``: one complex multiply rotates
      them. Scores are unchanged (queries and keys are permuted alike); values keep their order.
    """

    def __init__(self, layer: EncoderLayer, config: EncoderConfig) -> None:
        if layer.norm2.eps != layer.norm1.eps:
            raise ValueError("the step assumes one LayerNorm eps per layer")
        half, hidden = config.head_dim // 2, config.hidden
        pairs = torch.stack((torch.arange(half), torch.arange(half) + half), dim=1).flatten()
        heads = (torch.arange(config.heads)[:, None] * config.head_dim + pairs).flatten()
        rows = torch.cat((heads, hidden + heads, torch.arange(2 * hidden, 3 * hidden)))
        scale = torch.ones(3 * hidden, dtype=torch.float64)
        scale[:hidden] = config.head_dim**-0.5
        weight, bias = _fold_norm(layer.norm1, layer.qkv)
        self.qkv = (weight[rows] * scale[:, None], bias[rows] * scale)
        self.out = (layer.out.weight.detach().double(), layer.out.bias.detach().double())
        self.ff1 = _fold_norm(layer.norm2, layer.ff1)
        self.ff2 = (layer.ff2.weight.detach().double(), layer.ff2.bias.detach().double())
        self.eps = layer.norm1.eps


def _fold_norm(norm: torch.nn.LayerNorm, linear: torch.nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    """``W (n * g + b) + c = (W g) n + (W b + c)``: the float64 weight and bias after folding."""
    weight = linear.weight.detach().double()
    return weight * norm.weight.detach().double(), linear.bias.detach().double() + weight @ norm.bias.detach().double()


class _TorchStep:
    """The step in torch on the model's device and dtype, with a ``(layers, 2, streams, heads,
    context_frames, head_dim)`` key/value cache."""

    def __init__(
        self, model: CrossEmbodimentEncoder, layers: list[_FoldedLayer], context_frames: int, streams: int
    ) -> None:
        cfg = model.config
        parameter = next(model.parameters())
        self._model, self._like = model, parameter
        self._layers = [
            (*(tensor.to(parameter) for pair in (f.qkv, f.out, f.ff1, f.ff2) for tensor in pair), f.eps) for f in layers
        ]
        shape = (cfg.layers, 2, streams, cfg.heads, context_frames, cfg.head_dim)
        self._cache = torch.zeros(shape, device=parameter.device, dtype=parameter.dtype)
        self._complex = {torch.float16: torch.complex32, torch.float32: torch.complex64}.get(
            parameter.dtype, torch.complex128
        )

    @torch.inference_mode()
    def __call__(
        self, frame: np.ndarray | torch.Tensor, slot: int, keys: int, rotation: np.ndarray | None
    ) -> np.ndarray:
        model, cache, like = self._model, self._cache, self._like
        cfg = model.config
        streams, width = cache.shape[2], cfg.hidden
        x = torch.as_tensor(frame, device=like.device, dtype=like.dtype).reshape(streams, -1)
        hidden = F.linear(x, model.input_proj.weight, model.input_proj.bias)  # (S, H)
        if rotation is None:
            hidden += model.positional_encoding[slot]
        else:
            turn = torch.from_numpy(rotation).to(like.device, self._complex)
        split = (streams, 3, cfg.heads, cfg.head_dim)
        for (qkv_w, qkv_b, out_w, out_b, ff1_w, ff1_b, ff2_w, ff2_b, eps), layer_cache in zip(
            self._layers, cache, strict=True
        ):
            qkv = F.linear(F.layer_norm(hidden, (width,), eps=eps), qkv_w, qkv_b).view(split)
            if rotation is not None:  # queries and keys at once: their pairs are interleaved
                torch.view_as_complex(qkv[:, :2].unflatten(-1, (-1, 2))).mul_(turn)
            layer_cache[:, :, :, slot] = qkv[:, 1:].transpose(0, 1)
            past_keys, past_values = layer_cache[:, :, :, :keys]
            mixed = F.scaled_dot_product_attention(qkv[:, 0, :, None], past_keys, past_values, scale=1.0)
            hidden += F.linear(mixed.view(streams, width), out_w, out_b)
            inner = F.gelu(F.linear(F.layer_norm(hidden, (width,), eps=eps), ff1_w, ff1_b))
            hidden += F.linear(inner, ff2_w, ff2_b)
        return model.readout(hidden).float().cpu().numpy()

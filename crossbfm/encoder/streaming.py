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

import math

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
    same frames give byte-identical latents):

    * ``fast=False``: torch, on the model's device and dtype; equal to :func:`encode_sequence`
      with the same ``context_frames`` on the same history.
    * ``fast=True`` (CPU, fp32 models): the same step in numpy and OpenBLAS, within about 1e-5
      of the torch kernel (float32 rounding: alignment equal to 1e-8 on the default workspace). At one token per step the work is 18 small matrix-vector products and
      about 25 elementwise operators per layer, so the cost of calling an operator, not the
      arithmetic, sets the latency: numpy's is a third of torch's. OpenBLAS may use several
      threads; ``OPENBLAS_NUM_THREADS=1`` (set before numpy is imported) keeps it on one core.

    Only causal encoders can stream.
    """

    def __init__(
        self, model: CrossEmbodimentEncoder, *, context_frames: int, streams: int = 1, fast: bool = False
    ) -> None:
        if not model.config.causal:
            raise ValueError("a bidirectional encoder cannot stream; train with causal=True")
        _check_context(model, context_frames)
        parameter = next(model.parameters())
        if fast and (parameter.device.type != "cpu" or parameter.dtype != torch.float32):
            raise ValueError(
                f"fast=True needs an fp32 model on the CPU (this one is {parameter.dtype} on {parameter.device})"
            )
        self.model = model.eval()
        self.context_frames = context_frames
        self.streams = streams
        self.fast = fast
        layers = [_FoldedLayer(layer, model.config) for layer in model.layers]
        kernel = _NumpyStep if fast else _TorchStep
        self._kernel = kernel(model, layers, context_frames, streams)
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


class _NumpyStep:
    """The step in numpy (float32, CPU), with a ``(layers, streams, 2, heads, context_frames,
    head_dim)`` key/value cache.

    Matrices are stored transposed, ``(in, out)``, for ``x @ W``. Besides :class:`_FoldedLayer`'s
    rearrangement, the final LayerNorm is folded into the head, and GELU is computed as
    ``g(t) = t (1 + erf t)`` with ``t = u / sqrt(2)``: ``gelu(u) = g(t) / sqrt(2)``, the two
    factors folded into the feed-forward matrices.
    """

    def __init__(
        self, model: CrossEmbodimentEncoder, layers: list[_FoldedLayer], context_frames: int, streams: int
    ) -> None:
        from scipy.special import erf

        cfg = model.config
        self._erf, self._config = erf, cfg
        root_half = math.sqrt(0.5)
        self._layers = [
            (
                *_matrix(*f.qkv),
                *_matrix(*f.out),
                *_matrix(f.ff1[0] * root_half, f.ff1[1] * root_half),
                *_matrix(f.ff2[0] * root_half, f.ff2[1]),
                f.eps,
            )
            for f in layers
        ]
        self._input = _matrix(model.input_proj.weight.detach().double(), model.input_proj.bias.detach().double())
        self._head = (*_matrix(*_fold_norm(model.output_norm, model.head)), model.output_norm.eps)
        self._positions = None
        if not cfg.slides:
            self._positions = model.positional_encoding[:context_frames].numpy()
        self._mean = np.full((cfg.hidden, 1), 1.0 / cfg.hidden, np.float32)  # x @ mean: the mean over channels
        self._cache = np.zeros((cfg.layers, streams, 2, cfg.heads, context_frames, cfg.head_dim), np.float32)

    def _normalise(self, x: np.ndarray, eps: float) -> np.ndarray:
        """LayerNorm without affine over the last axis of ``(S, H)``."""
        centred = x - x @ self._mean
        spread = (centred * centred) @ self._mean
        spread += eps
        np.sqrt(spread, out=spread)
        centred /= spread
        return centred

    def __call__(
        self, frame: np.ndarray | torch.Tensor, slot: int, keys: int, rotation: np.ndarray | None
    ) -> np.ndarray:
        cfg, cache = self._config, self._cache
        streams, heads, head_dim, width = cache.shape[1], cfg.heads, cfg.head_dim, cfg.hidden
        frame = frame.numpy() if isinstance(frame, torch.Tensor) else frame
        x = np.asarray(frame, np.float32).reshape(streams, -1)
        hidden = x @ self._input[0]
        hidden += self._input[1]
        if rotation is None:
            hidden += self._positions[slot]
        for (qkv_w, qkv_b, out_w, out_b, ff1_w, ff1_b, ff2_w, ff2_b, eps), layer_cache in zip(
            self._layers, cache, strict=True
        ):
            qkv = self._normalise(hidden, eps) @ qkv_w
            qkv += qkv_b
            if rotation is not None:  # queries and keys at once: their pairs are interleaved
                pairs = qkv[:, : 2 * width].view(np.complex64).reshape(streams, 2 * heads, head_dim // 2)
                pairs *= rotation
            qkv = qkv.reshape(streams, 3, heads, head_dim)
            layer_cache[:, :, :, slot] = qkv[:, 1:]
            scores = qkv[:, 0, :, None] @ layer_cache[:, 0, :, :keys].swapaxes(-1, -2)  # (S, heads, 1, keys)
            scores -= np.maximum.reduce(scores, axis=-1, keepdims=True)
            np.exp(scores, out=scores)
            scores /= np.add.reduce(scores, axis=-1, keepdims=True)
            mixed = (scores @ layer_cache[:, 1, :, :keys]).reshape(streams, width) @ out_w
            mixed += out_b
            hidden += mixed
            inner = self._normalise(hidden, eps) @ ff1_w
            inner += ff1_b
            gated = self._erf(inner)
            gated += 1.0
            gated *= inner
            mixed = gated @ ff2_w
            mixed += ff2_b
            hidden += mixed
        head_w, head_b, head_eps = self._head
        latents = self._normalise(hidden, head_eps) @ head_w
        latents += head_b
        length = np.sqrt(np.add.reduce(latents * latents, axis=-1, keepdims=True))
        latents *= cfg.radius / np.maximum(length, cfg.sphere_eps)
        return latents


def _matrix(weight: torch.Tensor, bias: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """A linear map as float32 numpy ``(W^T, b)``, ``W^T`` contiguous ``(in, out)``."""
    return np.ascontiguousarray(weight.detach().T.float().numpy()), bias.detach().float().numpy()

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

    ``weights`` picks the format of the transformer layers' matrices (96 % of the weight bytes a
    step reads; the input projection and the head stay as the model has them):

    * ``"model"``: the model's own weights (fp32 as trained, any device): equal to
      :func:`encode_sequence` with the same ``context_frames`` on the same history;
    * ``"fp16"``: half-precision weights, fp32 arithmetic (fbgemm), CPU only: half the bytes,
      per-frame cosine to the ``"model"`` latents about 0.99999;
    * ``"int8"``: int8 weights with one scale per output channel, activations quantised per step
      (fbgemm dynamic quantisation), CPU only: a quarter of the bytes.

    Every format is deterministic: the same frames give byte-identical latents. Only causal
    encoders can stream.
    """

    def __init__(
        self,
        model: CrossEmbodimentEncoder,
        *,
        context_frames: int,
        streams: int = 1,
        weights: str = "model",
    ) -> None:
        if not model.config.causal:
            raise ValueError("a bidirectional encoder cannot stream; train with causal=True")
        _check_context(model, context_frames)
        if weights not in STREAM_WEIGHTS:
            raise ValueError(f"weights={weights!r} not in {STREAM_WEIGHTS}")
        parameter = next(model.parameters())  # the cache follows the model's device and dtype
        if weights != "model" and (parameter.device.type != "cpu" or parameter.dtype != torch.float32):
            raise ValueError(
                f"weights={weights!r} needs an fp32 model on the CPU (this one is {parameter.dtype} on {parameter.device})"
            )
        self.model = model.eval()
        self.context_frames = context_frames
        self.streams = streams
        self.weights = weights
        cfg = model.config
        self._device, self._dtype = parameter.device, parameter.dtype
        # keys and values of every layer: (layers, 2, streams, heads, context_frames, head_dim)
        self._cache = torch.zeros(
            (cfg.layers, 2, streams, cfg.heads, context_frames, cfg.head_dim), device=self._device, dtype=self._dtype
        )
        self._layers = [_StepLayer(layer, cfg, weights) for layer in model.layers]
        self._frequencies = rotary_frequencies(cfg.head_dim).numpy()  # float64 [rad / frame]
        self.frames_seen = 0

    def reset(self) -> None:
        """Forget the history (a new clip)."""
        self.frames_seen = 0

    @torch.inference_mode()
    def step(self, frame: np.ndarray | torch.Tensor) -> np.ndarray:
        """One frame ``(streams, 163)`` (or ``(163,)`` with one stream) -> latents ``(streams, 256)``."""
        cfg, model, streams = self.model.config, self.model, self.streams
        x = torch.as_tensor(frame, device=self._device, dtype=self._dtype).reshape(streams, -1)
        hidden = F.linear(x, model.input_proj.weight, model.input_proj.bias)  # (S, H)
        rotation = None
        if cfg.slides:
            slot, keys = self.frames_seen % self.context_frames, min(self.frames_seen + 1, self.context_frames)
            # e^{i * angle} of each rotary pair, the angle formed in float64 (exact for any stream length)
            turn = np.exp(1j * (self.frames_seen * self._frequencies)).astype(np.complex64)
            rotation = torch.from_numpy(turn).to(self._device, _complex(self._dtype))
        else:  # restart the context every context_frames frames
            slot = keys = self.frames_seen % self.context_frames
            keys += 1
            hidden += model.positional_encoding[slot]
        split = (streams, 3, cfg.heads, cfg.head_dim)
        for layer, cache in zip(self._layers, self._cache, strict=True):
            qkv = layer.qkv(F.layer_norm(hidden, (cfg.hidden,), eps=layer.eps)).view(split)
            if rotation is not None:  # queries and keys at once: their pairs are interleaved (see _StepLayer)
                torch.view_as_complex(qkv[:, :2].unflatten(-1, (-1, 2))).mul_(rotation)
            cache[:, :, :, slot] = qkv[:, 1:].transpose(0, 1)
            keys_values = cache[:, :, :, :keys]
            mixed = F.scaled_dot_product_attention(qkv[:, 0, :, None], *keys_values, scale=1.0)  # q pre-scaled
            hidden += layer.out(mixed.view(streams, cfg.hidden))
            hidden += layer.ff2(F.gelu(layer.ff1(F.layer_norm(hidden, (cfg.hidden,), eps=layer.eps))))
        self.frames_seen += 1
        return model.readout(hidden).float().cpu().numpy()


STREAM_WEIGHTS = ("model", "fp16", "int8")
"""Weight formats of :class:`StreamingEncoder`'s layers."""


def _complex(dtype: torch.dtype) -> torch.dtype:
    return {torch.float16: torch.complex32, torch.float32: torch.complex64, torch.float64: torch.complex128}[dtype]


class _StepLayer:
    """One :class:`EncoderLayer` rearranged for a one-token step (the same function of its input).

    * Each LayerNorm's scale and shift are folded into the linear map after it (the step's
      LayerNorms have no affine part).
    * The attention scale ``1 / sqrt(head_dim)`` is folded into the query rows.
    * The query and key rows of each head are reordered so that rotary pair ``j`` (channels ``j``
      and ``j + head_dim / 2``) lies in channels ``2j, 2j + 1``: one complex multiply rotates
      them. Scores are unchanged (queries and keys are permuted alike); values keep their order.
    """

    def __init__(self, layer: EncoderLayer, config: EncoderConfig, weights: str) -> None:
        half = config.head_dim // 2
        pairs = torch.stack((torch.arange(half), torch.arange(half) + half), dim=1).flatten()
        heads = (torch.arange(config.heads)[:, None] * config.head_dim + pairs).flatten()
        hidden = config.hidden
        rows = torch.cat((heads, hidden + heads, torch.arange(2 * hidden, 3 * hidden)))
        qkv_weight, qkv_bias = _fold_norm(layer.norm1, layer.qkv)
        scale = torch.ones(3 * hidden, dtype=torch.float64)
        scale[:hidden] = config.head_dim**-0.5
        self.qkv = _Linear(qkv_weight[rows] * scale[:, None], qkv_bias[rows] * scale, weights, layer.qkv.weight)
        self.out = _Linear(layer.out.weight.double(), layer.out.bias.double(), weights, layer.out.weight)
        self.ff1 = _Linear(*_fold_norm(layer.norm2, layer.ff1), weights, layer.ff1.weight)
        self.ff2 = _Linear(layer.ff2.weight.double(), layer.ff2.bias.double(), weights, layer.ff2.weight)
        self.eps = layer.norm1.eps
        if layer.norm2.eps != self.eps:
            raise ValueError("the step assumes one LayerNorm eps per layer")


def _fold_norm(norm: torch.nn.LayerNorm, linear: torch.nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    """``W (n * g + b) + c = (W g) n + (W b + c)``: the float64 weight and bias after folding."""
    weight = linear.weight.double()
    return weight * norm.weight.double(), linear.bias.double() + weight @ norm.bias.double()


class _Linear:
    """``y = x W^T + b`` with ``W`` kept as the model's dtype, fp16 or per-channel int8 (fbgemm)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, weights: str, like: torch.Tensor) -> None:
        weight, bias = weight.to(like), bias.to(like)
        if weights == "model":
            self._op, self._args = F.linear, (weight, bias)
        elif weights == "fp16":
            self._op, self._args = torch.ops.quantized.linear_dynamic_fp16, (torch.ops.quantized.linear_prepack_fp16(weight, bias),)
        else:
            scales = weight.abs().amax(dim=1).clamp_min(1e-12).double() / 127
            zero = torch.zeros(len(scales), dtype=torch.long)
            quantised = torch.quantize_per_channel(weight, scales, zero, 0, torch.qint8)
            # reduce_range: 7-bit activations, which fbgemm's int16 accumulation needs without VNNI
            self._op, self._args = torch.ops.quantized.linear_dynamic, (torch.ops.quantized.linear_prepack(quantised, bias), True)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self._op(x, *self._args)

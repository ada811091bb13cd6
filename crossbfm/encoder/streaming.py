"""Inference over whole clips and one frame at a time.

The encoder is trained on windows of ``window_frames`` frames (positions 0..T-1), so inference
uses the same context: a clip is cut into consecutive chunks of ``context_frames`` frames, each
encoded from position 0 (:func:`encode_sequence`). :class:`StreamingEncoder` reproduces that
result frame by frame with a key/value cache per layer, cleared at every chunk boundary: one step
costs one token through the trunk plus attention over at most ``context_frames`` cached keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from crossbfm.encoder.model import CrossEmbodimentEncoder


@torch.inference_mode()
def encode_sequence(
    model: CrossEmbodimentEncoder,
    features: np.ndarray,
    *,
    context_frames: int,
    chunk_batch: int = 64,
) -> np.ndarray:
    """Latents of one clip: ``(T, 163)`` -> ``(T, 256)`` float32, in chunks of ``context_frames``.

    ``chunk_batch`` chunks go through the model at once; it changes speed, not the result.
    """
    if context_frames > model.config.max_len:
        raise ValueError(f"context_frames={context_frames} exceeds max_len={model.config.max_len}")
    model.eval()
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


class StreamingEncoder:
    """Feed canonical frames one at a time (for ``streams`` robots at once), get ``z_t`` each step.

    Equal to :func:`encode_sequence` with the same ``context_frames`` on the same history. Only
    causal encoders can stream.
    """

    def __init__(self, model: CrossEmbodimentEncoder, *, context_frames: int, streams: int = 1) -> None:
        if not model.config.causal:
            raise ValueError("a bidirectional encoder cannot stream; train with causal=True")
        if context_frames > model.config.max_len:
            raise ValueError(f"context_frames={context_frames} exceeds max_len={model.config.max_len}")
        self.model = model.eval()
        self.context_frames = context_frames
        self.streams = streams
        cfg = model.config
        weight = next(model.parameters())  # the cache follows the model's device and dtype
        head_dim = cfg.hidden // cfg.heads
        shape = (cfg.layers, streams, cfg.heads, context_frames, head_dim)
        self._keys = torch.zeros(shape, device=weight.device, dtype=weight.dtype)
        self._values = torch.zeros(shape, device=weight.device, dtype=weight.dtype)
        # The step calls torch.nn.functional on the layers' own parameters (no module dispatch):
        # at one token per step, call overhead is a third of the latency.
        self._layers = [
            _LayerWeights.of(layer, self._keys[i], self._values[i]) for i, layer in enumerate(model.trunk.layers)
        ]
        self._position = 0
        self.frames_seen = 0

    def reset(self) -> None:
        """Forget the history (a new clip)."""
        self._position = 0
        self.frames_seen = 0

    @torch.inference_mode()
    def step(self, frame: np.ndarray | torch.Tensor) -> np.ndarray:
        """One frame ``(streams, 163)`` (or ``(163,)`` with one stream) -> latents ``(streams, 256)``."""
        x = torch.as_tensor(frame, device=self._keys.device).to(self._keys.dtype).reshape(self.streams, -1)
        if self._position == self.context_frames:
            self._position = 0
        position = self._position
        cfg = self.model.config
        streams, width, heads = self.streams, cfg.hidden, cfg.heads
        split = (streams, 3, heads, 1, width // heads)
        embed = self.model.input_proj
        hidden = F.linear(x, embed.weight, embed.bias) + self.model.positional_encoding[position]  # (S, H)
        for w in self._layers:
            q, k, v = F.linear(F.layer_norm(hidden, (width,), *w.norm1, w.eps), *w.qkv).view(split).unbind(1)
            w.keys[:, :, position : position + 1] = k  # (S, heads, 1, head_dim)
            w.values[:, :, position : position + 1] = v
            mixed = F.scaled_dot_product_attention(q, w.keys[:, :, : position + 1], w.values[:, :, : position + 1])
            hidden = hidden + F.linear(mixed.view(streams, width), *w.out)
            inner = F.gelu(F.linear(F.layer_norm(hidden, (width,), *w.norm2, w.eps), *w.ff1))
            hidden = hidden + F.linear(inner, *w.ff2)
        self._position = position + 1
        self.frames_seen += 1
        return self.model.readout(hidden).float().cpu().numpy()


@dataclass(frozen=True)
class _LayerWeights:
    """One pre-LN encoder layer's parameters as ``(weight, bias)`` pairs, plus its cache slices."""

    norm1: tuple[torch.Tensor, torch.Tensor]
    qkv: tuple[torch.Tensor, torch.Tensor]
    out: tuple[torch.Tensor, torch.Tensor]
    norm2: tuple[torch.Tensor, torch.Tensor]
    ff1: tuple[torch.Tensor, torch.Tensor]
    ff2: tuple[torch.Tensor, torch.Tensor]
    eps: float
    keys: torch.Tensor  # (S, heads, context, head_dim)
    values: torch.Tensor

    @classmethod
    def of(cls, layer: torch.nn.TransformerEncoderLayer, keys: torch.Tensor, values: torch.Tensor) -> _LayerWeights:
        if layer.activation is not F.gelu or not layer.norm_first:
            raise ValueError("streaming supports the encoder's pre-LN GELU layers only")
        attn = layer.self_attn
        return cls(
            norm1=(layer.norm1.weight, layer.norm1.bias),
            qkv=(attn.in_proj_weight, attn.in_proj_bias),
            out=(attn.out_proj.weight, attn.out_proj.bias),
            norm2=(layer.norm2.weight, layer.norm2.bias),
            ff1=(layer.linear1.weight, layer.linear1.bias),
            ff2=(layer.linear2.weight, layer.linear2.bias),
            eps=layer.norm1.eps,
            keys=keys,
            values=values,
        )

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

from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderLayer, rotary_frequencies, rotary_tables, rotate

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

    Equal to :func:`encode_sequence` with the same ``context_frames`` on the same history. Only
    causal encoders can stream.
    """

    def __init__(self, model: CrossEmbodimentEncoder, *, context_frames: int, streams: int = 1) -> None:
        if not model.config.causal:
            raise ValueError("a bidirectional encoder cannot stream; train with causal=True")
        _check_context(model, context_frames)
        self.model = model.eval()
        self.context_frames = context_frames
        self.streams = streams
        cfg = model.config
        weight = next(model.parameters())  # the cache follows the model's device and dtype
        shape = (cfg.layers, streams, cfg.heads, context_frames, cfg.head_dim)
        self._keys = torch.zeros(shape, device=weight.device, dtype=weight.dtype)
        self._values = torch.zeros(shape, device=weight.device, dtype=weight.dtype)
        # The step calls torch.nn.functional on the layers' own parameters (no module dispatch):
        # at one token per step, call overhead is a third of the latency.
        self._layers = [_LayerWeights(layer) for layer in model.layers]
        self._frequencies = rotary_frequencies(cfg.head_dim, weight.device)
        self.frames_seen = 0

    def reset(self) -> None:
        """Forget the history (a new clip)."""
        self.frames_seen = 0

    @torch.inference_mode()
    def step(self, frame: np.ndarray | torch.Tensor) -> np.ndarray:
        """One frame ``(streams, 163)`` (or ``(163,)`` with one stream) -> latents ``(streams, 256)``."""
        x = torch.as_tensor(frame, device=self._keys.device).to(self._keys.dtype).reshape(self.streams, -1)
        cfg = self.model.config
        streams, width = self.streams, cfg.hidden
        split = (streams, 3, cfg.heads, 1, cfg.head_dim)
        embed = self.model.input_proj
        hidden = F.linear(x, embed.weight, embed.bias)  # (S, H)
        rotary = None
        if cfg.slides:
            slot, keys = self.frames_seen % self.context_frames, min(self.frames_seen + 1, self.context_frames)
            position = torch.tensor([self.frames_seen], device=x.device)
            rotary = rotary_tables(position, self._frequencies)
        else:  # restart the context every context_frames frames
            slot = keys = self.frames_seen % self.context_frames
            keys += 1
            hidden = hidden + self.model.positional_encoding[slot]
        for w, cached_k, cached_v in zip(self._layers, self._keys, self._values, strict=True):
            qkv = F.linear(F.layer_norm(hidden, (width,), *w.norm1, w.eps), *w.qkv).view(split)
            if rotary is None:
                q, k, v = qkv.unbind(1)
            else:  # queries and keys rotated in one call
                (q, k), v = rotate(qkv[:, :2], *rotary).unbind(1), qkv[:, 2]
            cached_k[:, :, slot : slot + 1] = k  # (S, heads, 1, head_dim)
            cached_v[:, :, slot : slot + 1] = v
            mixed = F.scaled_dot_product_attention(q, cached_k[:, :, :keys], cached_v[:, :, :keys])
            hidden = hidden + F.linear(mixed.view(streams, width), *w.out)
            inner = F.gelu(F.linear(F.layer_norm(hidden, (width,), *w.norm2, w.eps), *w.ff1))
            hidden = hidden + F.linear(inner, *w.ff2)
        self.frames_seen += 1
        return self.model.readout(hidden).float().cpu().numpy()


class _LayerWeights:
    """One :class:`EncoderLayer`'s parameters as ``(weight, bias)`` pairs (read once, not per step)."""

    def __init__(self, layer: EncoderLayer) -> None:
        self.norm1 = (layer.norm1.weight, layer.norm1.bias)
        self.qkv = (layer.qkv.weight, layer.qkv.bias)
        self.out = (layer.out.weight, layer.out.bias)
        self.norm2 = (layer.norm2.weight, layer.norm2.bias)
        self.ff1 = (layer.ff1.weight, layer.ff1.bias)
        self.ff2 = (layer.ff2.weight, layer.ff2.bias)
        self.eps = layer.norm1.eps

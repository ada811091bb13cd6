"""The robot-independent encoder: canonical frames (T, 163) -> latents on the sphere (T, 256).

Architecture (CrossBFM paper): ``Linear(163 -> H)`` -> 4 pre-LayerNorm transformer layers
(8 heads, feed-forward 4H, GELU, dropout 0, attention through ``F.scaled_dot_product_attention``)
-> ``LayerNorm(H)`` -> ``Linear(H -> 256)`` -> projection onto the sphere of radius ``sqrt(256) = 16``.
Causal by default: frame ``t`` attends to frames ``<= t`` only; ``causal=False`` gives the
bidirectional variant.

Positions (``EncoderConfig.positions``):

* ``"rotary"`` (default): rotary position embedding of queries and keys (Su et al., RoFormer), so
  attention scores depend only on the offset between two frames, never on where the window
  starts. A causal rotary encoder with an attention window of ``C`` frames
  (``attention_window``) therefore runs over a clip of any length without resetting: frame ``t``
  attends to frames ``t - C + 1 .. t`` in every layer, the key/value cache of a stream slides.
* ``"absolute"``: the paper's sinusoidal table added to the input (max length ``max_len``): a
  frame's latent depends on its index in the window, so inference restarts the context every
  ``C`` frames (kept as the baseline of the encoder benchmark).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from crossbfm.datasets.canonical import CANONICAL_DIM
from crossbfm.errors import ConfigError

LATENT_DIM = 256
"""Width of the source BFM latent (BFM-Zero: d = 256, on the sphere of radius sqrt(d))."""
ROTARY_BASE = 10000.0
"""Wavelength base of the rotary frequencies (RoFormer)."""


@dataclass(frozen=True, kw_only=True)
class EncoderConfig:
    """Shape of one encoder. ``hidden=256`` is the paper's unified encoder (about 3.27M parameters)."""

    hidden: int = 256
    layers: int = 4
    heads: int = 8
    ff_multiplier: int = 4
    max_len: int = 1024
    """Longest window of an ``"absolute"`` encoder (the size of its sinusoidal table)."""
    causal: bool = True
    positions: Literal["rotary", "absolute"] = "rotary"
    input_dim: int = CANONICAL_DIM
    latent_dim: int = LATENT_DIM
    sphere_eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.hidden % self.heads:
            raise ConfigError(f"encoder hidden={self.hidden} must be a positive multiple of heads={self.heads}")
        if (self.hidden // self.heads) % 2:
            raise ConfigError(
                f"encoder head width hidden/heads={self.hidden // self.heads} must be even (rotary and sinusoidal pairs)"
            )
        if self.layers <= 0 or self.max_len <= 0:
            raise ConfigError(f"encoder layers={self.layers} and max_len={self.max_len} must be positive")
        if self.positions not in ("rotary", "absolute"):
            raise ConfigError(f"encoder positions={self.positions!r} not in ('rotary', 'absolute')")

    @property
    def radius(self) -> float:
        """Radius of the latent sphere, ``sqrt(latent_dim)``."""
        return math.sqrt(self.latent_dim)

    @property
    def head_dim(self) -> int:
        return self.hidden // self.heads

    @property
    def slides(self) -> bool:
        """Whether inference keeps a sliding context (causal rotary) instead of restarting it."""
        return self.causal and self.positions == "rotary"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EncoderConfig:
        return cls(**json.loads(text))


def sinusoidal_encoding(max_len: int, width: int) -> torch.Tensor:
    """Vaswani et al. positional encoding, ``(max_len, width)``: sin on even, cos on odd channels."""
    position = torch.arange(max_len, dtype=torch.float64)[:, None]
    frequency = torch.exp(torch.arange(0, width, 2, dtype=torch.float64) * (-math.log(10000.0) / width))
    table = torch.zeros(max_len, width, dtype=torch.float64)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency)
    return table.float()


def rotary_frequencies(head_dim: int, device: torch.device | None = None) -> torch.Tensor:
    """``(head_dim / 2,)`` float64 angular frequencies [rad / frame] of the rotary pairs."""
    return ROTARY_BASE ** (-torch.arange(0, head_dim, 2, dtype=torch.float64, device=device) / head_dim)


def rotary_tables(positions: torch.Tensor, frequencies: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)``, each ``(N, head_dim / 2)`` float32, of integer frame ``positions`` ``(N,)``.

    Angles are formed in float64, so a stream millions of frames long rotates as exactly as
    position 0 (the relative offset is what attention sees).
    """
    angle = positions.to(torch.float64)[:, None] * frequencies
    return torch.cos(angle).float(), torch.sin(angle).float()


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotary embedding of ``(..., N, head_dim)`` by ``(N, head_dim / 2)`` tables (halves paired)."""
    first, second = x.chunk(2, dim=-1)
    return torch.cat((first * cos - second * sin, second * cos + first * sin), dim=-1)


def window_mask(frames: int, window: int, device: torch.device | None = None) -> torch.Tensor:
    """``(frames, frames)`` bool, ``True`` where frame ``i`` may attend to ``j``: ``0 <= i - j < window``."""
    offset = torch.arange(frames, device=device)[:, None] - torch.arange(frames, device=device)[None, :]
    return (offset >= 0) & (offset < window)


def project_to_sphere(y: torch.Tensor, radius: float, eps: float) -> torch.Tensor:
    """``radius * y / max(|y|, eps)`` over the last axis."""
    return radius * F.normalize(y, dim=-1, eps=eps)


class EncoderLayer(nn.Module):
    """Pre-LN transformer layer: ``x + attn(LN(x))``, then ``x + FF(LN(x))`` with a GELU feed-forward."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        hidden = config.hidden
        self.heads = config.heads
        self.norm1 = nn.LayerNorm(hidden)
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.out = nn.Linear(hidden, hidden)
        self.norm2 = nn.LayerNorm(hidden)
        self.ff1 = nn.Linear(hidden, config.ff_multiplier * hidden)
        self.ff2 = nn.Linear(config.ff_multiplier * hidden, hidden)

    def forward(
        self,
        x: torch.Tensor,
        rotary: tuple[torch.Tensor, torch.Tensor] | None,
        mask: torch.Tensor | None,
        is_causal: bool,
    ) -> torch.Tensor:
        """``x``: ``(B, T, H)``; ``mask``: bool ``(T, T)`` or ``(B, 1, T, T)``, ``True`` = may attend."""
        batch, frames, hidden = x.shape
        # (3, B, heads, T, head_dim)
        q, k, v = self.qkv(self.norm1(x)).view(batch, frames, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        if rotary is not None:
            q, k = rotate(q, *rotary), rotate(k, *rotary)
        mixed = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal and mask is None)
        x = x + self.out(mixed.transpose(1, 2).reshape(batch, frames, hidden))
        return x + self.ff2(F.gelu(self.ff1(self.norm2(x))))


class CrossEmbodimentEncoder(nn.Module):
    """Canonical frames ``(B, T, 163)`` -> latents ``(B, T, 256)`` with ``|z| = 16``."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.input_proj = nn.Linear(config.input_dim, config.hidden)
        if config.positions == "absolute":
            self.register_buffer(
                "positional_encoding", sinusoidal_encoding(config.max_len, config.hidden), persistent=False
            )
        self.layers = nn.ModuleList(EncoderLayer(config) for _ in range(config.layers))
        self.output_norm = nn.LayerNorm(config.hidden)
        self.head = nn.Linear(config.hidden, config.latent_dim)

    def embed(self, features: torch.Tensor) -> torch.Tensor:
        """Input projection (plus the sinusoidal table when absolute): ``(B, T, 163)`` -> ``(B, T, H)``."""
        hidden = self.input_proj(features)
        if self.config.positions == "rotary":
            return hidden
        frames = features.shape[1]
        if frames > self.config.max_len:
            raise ValueError(
                f"sequence of {frames} frames exceeds the encoder's max_len={self.config.max_len}; "
                f"encode long clips with crossbfm.encoder.encode_sequence"
            )
        return hidden + self.positional_encoding[:frames]

    def readout(self, hidden: torch.Tensor) -> torch.Tensor:
        """Final LayerNorm, head and sphere projection: ``(..., H)`` -> ``(..., 256)``."""
        cfg = self.config
        return project_to_sphere(self.head(self.output_norm(hidden)), cfg.radius, cfg.sphere_eps)

    def forward(
        self, features: torch.Tensor, valid: torch.Tensor | None = None, *, attention_window: int | None = None
    ) -> torch.Tensor:
        """Latents for every frame.

        Args:
            features: ``(B, T, 163)`` canonical frames.
            valid: ``(B, T)`` bool, ``False`` on padding after the end of a short window. Padding
                never influences valid frames (it is masked as a key; with causal attention it
                lies in the future of every valid frame anyway).
            attention_window: causal encoders only: frame ``t`` attends to the frames
                ``t - attention_window + 1 .. t`` (``None``: every earlier frame of the window).
        Returns:
            ``(B, T, 256)`` latents with norm ``sqrt(256)``.
        """
        cfg = self.config
        frames = features.shape[1]
        mask = None
        if attention_window is not None:
            if not cfg.causal:
                raise ValueError("attention_window needs a causal encoder")
            mask = window_mask(frames, attention_window, features.device)
        elif not cfg.causal and valid is not None:
            mask = valid[:, None, None, :]  # (B, 1, 1, T): padding is never a key
        rotary = None
        if cfg.positions == "rotary":
            positions = torch.arange(frames, device=features.device)
            rotary = rotary_tables(positions, rotary_frequencies(cfg.head_dim, features.device))
        hidden = self.embed(features)
        for layer in self.layers:
            hidden = layer(hidden, rotary, mask, cfg.causal)
        return self.readout(hidden)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

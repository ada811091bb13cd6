"""The robot-independent encoder: canonical frames (T, 163) -> latents on the sphere (T, 256).

Architecture (CrossBFM paper): ``Linear(163 -> H)`` + sinusoidal positional encoding
(max length 1024, a non-persistent buffer) -> 4 pre-LayerNorm transformer encoder layers
(8 heads, feed-forward 4H, GELU, dropout 0) -> ``LayerNorm(H)`` -> ``Linear(H -> 256)`` ->
projection onto the sphere of radius ``sqrt(256) = 16``. Causal by default: frame ``t`` attends
to frames ``<= t`` only; ``causal=False`` gives the bidirectional variant.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from crossbfm.datasets.canonical import CANONICAL_DIM
from crossbfm.errors import ConfigError

LATENT_DIM = 256
"""Width of the source BFM latent (BFM-Zero: d = 256, on the sphere of radius sqrt(d))."""


@dataclass(frozen=True, kw_only=True)
class EncoderConfig:
    """Shape of one encoder. ``hidden=256`` is the paper's unified encoder (about 3.27M parameters)."""

    hidden: int = 256
    layers: int = 4
    heads: int = 8
    ff_multiplier: int = 4
    max_len: int = 1024
    causal: bool = True
    input_dim: int = CANONICAL_DIM
    latent_dim: int = LATENT_DIM
    sphere_eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.hidden % self.heads:
            raise ConfigError(f"encoder hidden={self.hidden} must be a positive multiple of heads={self.heads}")
        if self.hidden % 2:
            raise ConfigError(f"encoder hidden={self.hidden} must be even (sinusoidal encoding)")
        if self.layers <= 0 or self.max_len <= 0:
            raise ConfigError(f"encoder layers={self.layers} and max_len={self.max_len} must be positive")

    @property
    def radius(self) -> float:
        """Radius of the latent sphere, ``sqrt(latent_dim)``."""
        return math.sqrt(self.latent_dim)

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


def project_to_sphere(y: torch.Tensor, radius: float, eps: float) -> torch.Tensor:
    """``radius * y / max(|y|, eps)`` over the last axis."""
    return radius * F.normalize(y, dim=-1, eps=eps)


class CrossEmbodimentEncoder(nn.Module):
    """Canonical frames ``(B, T, 163)`` -> latents ``(B, T, 256)`` with ``|z| = 16``."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.input_proj = nn.Linear(config.input_dim, config.hidden)
        self.register_buffer(
            "positional_encoding",
            sinusoidal_encoding(config.max_len, config.hidden),
            persistent=False,
        )
        layer = nn.TransformerEncoderLayer(
            d_model=config.hidden,
            nhead=config.heads,
            dim_feedforward=config.ff_multiplier * config.hidden,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.trunk = nn.TransformerEncoder(layer, num_layers=config.layers, enable_nested_tensor=False)
        self.output_norm = nn.LayerNorm(config.hidden)
        self.head = nn.Linear(config.hidden, config.latent_dim)

    def embed(self, features: torch.Tensor) -> torch.Tensor:
        """Input projection plus positional encoding: ``(B, T, 163)`` -> ``(B, T, H)``."""
        frames = features.shape[1]
        if frames > self.config.max_len:
            raise ValueError(
                f"sequence of {frames} frames exceeds the encoder's max_len={self.config.max_len}; "
                f"encode long clips with crossbfm.encoder.encode_sequence"
            )
        return self.input_proj(features) + self.positional_encoding[:frames]

    def readout(self, hidden: torch.Tensor) -> torch.Tensor:
        """Final LayerNorm, head and sphere projection: ``(..., H)`` -> ``(..., 256)``."""
        cfg = self.config
        return project_to_sphere(self.head(self.output_norm(hidden)), cfg.radius, cfg.sphere_eps)

    def forward(self, features: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Latents for every frame.

        Args:
            features: ``(B, T, 163)`` canonical frames.
            valid: ``(B, T)`` bool, ``False`` on padding after the end of a short window. Padding
                never influences valid frames (it is masked as a key; with causal attention it
                lies in the future of every valid frame anyway).
        Returns:
            ``(B, T, 256)`` latents with norm ``sqrt(256)``.
        """
        frames = features.shape[1]
        mask = None
        if self.config.causal:
            mask = nn.Transformer.generate_square_subsequent_mask(frames, device=features.device)
        padding = None if valid is None or self.config.causal else ~valid
        hidden = self.trunk(
            self.embed(features),
            mask=mask,
            src_key_padding_mask=padding,
            is_causal=self.config.causal,
        )
        return self.readout(hidden)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

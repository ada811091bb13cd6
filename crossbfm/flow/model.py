"""The velocity field of the latent generator: a conditional rectified-flow transformer.

Architecture (CrossBFM paper, appendix "latent generator"): one token per frame of a chunk of
``H = 64`` latents, made of the noised latent ``z_t`` (256) concatenated with a sinusoidal
embedding of the flow time ``t`` and projected to the model width. A stack of pre-LayerNorm blocks
(RoPE self-attention over the chunk's frames, cross-attention to a condition memory, GELU
feed-forward) ends in ``LayerNorm`` and a linear head predicting the clean chunk ``z_1`` (256 per
frame); the velocity of the straight interpolant follows from it, ``v = (z_1_hat - z_t) / (1 - t)``.
The head predicts the clean latents rather than the velocity ``z_1 - eps`` because the velocity
carries the 256-d noise of every frame, which a trunk narrower than the latent cannot pass through
(a width-32 model regressing the velocity directly stalls at a loss of ~0.9 per dimension, the noise
it cannot represent); the clean latents lie on a low-dimensional set that any width can model.

Conditions, each optional (a dropped condition is its NULL form, so training dropout and leaving a
condition out at sampling time are one and the same):

* **mode** (memory token 0): one learned embedding per behaviour, plus the NULL row (index
  ``len(modes)``) for the unconditional token and clips whose name does not parse;
* **history** (memory tokens 1..16): the 16 latents preceding the chunk, each projected and given
  a learned slot embedding; missing frames (before a clip's start, or the whole history when
  dropped) are masked out of the cross-attention keys;
* **motion**: per-frame motion features (163-d canonical frames) embedded and added to every frame
  token through a scalar gate initialised to 0, so at initialisation the motion has no effect;
  dropped motion (or frames without motion) adds nothing.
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
from crossbfm.encoder.model import LATENT_DIM, project_to_sphere
from crossbfm.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class FlowConfig:
    """Shape of one velocity field. ``width=512, layers=6, heads=8`` is the paper's model."""

    modes: tuple[str, ...]
    """Behaviour names, in embedding order; row ``len(modes)`` is the NULL token."""
    width: int = 512
    layers: int = 6
    heads: int = 8
    ff_multiplier: int = 2
    chunk_frames: int = 64
    history_frames: int = 16
    time_dim: int = 64
    """Width of the sinusoidal flow-time embedding concatenated to every frame's noised latent."""
    latent_dim: int = LATENT_DIM
    motion_dim: int = CANONICAL_DIM
    rope_base: float = 10_000.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.width % self.heads or (self.width // self.heads) % 2:
            raise ConfigError(
                f"flow width={self.width} must be a positive multiple of heads={self.heads} with an even head width (RoPE)"
            )
        for name in ("layers", "ff_multiplier", "chunk_frames", "history_frames", "time_dim"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"flow {name}={getattr(self, name)} must be positive")
        if self.time_dim % 2:
            raise ConfigError(f"flow time_dim={self.time_dim} must be even (sin and cos halves)")
        if len(set(self.modes)) != len(self.modes):
            raise ConfigError(f"flow modes {self.modes} repeat a name")

    @property
    def radius(self) -> float:
        """Radius of the latent sphere, ``sqrt(latent_dim)`` (16 for BFM-Zero's d = 256)."""
        return math.sqrt(self.latent_dim)

    @property
    def null_mode(self) -> int:
        """Index of the NULL mode row."""
        return len(self.modes)

    def mode_index(self, mode: str | None) -> int:
        """Embedding row of ``mode`` (``None``: NULL); an unknown name is a :class:`ConfigError`."""
        if mode is None:
            return self.null_mode
        if mode not in self.modes:
            raise ConfigError(f"mode {mode!r} is not one the flow model was trained on; modes: {list(self.modes)}")
        return self.modes.index(mode)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> FlowConfig:
        values = json.loads(text)
        return cls(**{**values, "modes": tuple(values["modes"])})


@dataclass(frozen=True)
class FlowCondition:
    """The conditions of a batch of ``B`` chunks; ``None`` means dropped (the NULL form).

    Attributes:
        mode: ``(B,)`` int64 mode rows (``FlowConfig.null_mode`` for none).
        history: ``(B, 16, 256)`` preceding latents, with ``history_valid`` ``(B, 16)`` bool.
        motion: ``(B, T, 163)`` motion features, with ``motion_valid`` ``(B, T)`` bool.
    """

    mode: torch.Tensor | None = None
    history: torch.Tensor | None = None
    history_valid: torch.Tensor | None = None
    motion: torch.Tensor | None = None
    motion_valid: torch.Tensor | None = None

    def dropped(
        self, keep_mode: torch.Tensor, keep_history: torch.Tensor, keep_motion: torch.Tensor, null_mode: int
    ) -> FlowCondition:
        """Per-chunk condition dropout: where ``keep_*`` ``(B,)`` is False, the condition becomes NULL."""
        return FlowCondition(
            mode=None if self.mode is None else torch.where(keep_mode, self.mode, null_mode),
            history=self.history,
            history_valid=_kept(self.history, self.history_valid, keep_history),
            motion=self.motion,
            motion_valid=_kept(self.motion, self.motion_valid, keep_motion),
        )

    def stacked(self, other: FlowCondition) -> FlowCondition:
        """``self`` and ``other`` (same fields given) on one batch axis: ``(2B, ...)``."""
        fields = {}
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if (a is None) != (b is None):
                raise ValueError(f"cannot stack conditions: {f.name} given on one side only")
            fields[f.name] = None if a is None else torch.cat([a, b])
        return FlowCondition(**fields)

    def unconditional(self, null_mode: int) -> FlowCondition:
        """The same batch with every condition in its NULL form (same tensor shapes, for batching)."""
        given = [v for v in (self.mode, self.history, self.motion) if v is not None]
        if not given:
            return self
        drop = torch.zeros(len(given[0]), dtype=torch.bool, device=given[0].device)
        return self.dropped(drop, drop, drop, null_mode)


def _kept(values: torch.Tensor | None, valid: torch.Tensor | None, keep: torch.Tensor) -> torch.Tensor | None:
    """The frame mask ``(B, L)`` of ``values`` ``(B, L, ...)`` (all valid when not given), cleared where ``keep`` is False."""
    if values is None:
        return None
    given = valid if valid is not None else torch.ones(values.shape[:2], dtype=torch.bool, device=values.device)
    return given & keep[:, None]


def time_embedding(t: torch.Tensor, width: int) -> torch.Tensor:
    """Sinusoidal embedding ``(B, width)`` of flow times ``t`` ``(B,)`` in [0, 1] (scaled by 1000, as DiT does)."""
    half = width // 2
    frequency = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angle = 1000.0 * t.float()[:, None] * frequency[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def rotary_tables(frames: int, head_width: int, base: float, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos, sin`` ``(frames, head_width / 2)`` of rotary position embeddings."""
    inverse = 1.0 / base ** (torch.arange(0, head_width, 2, device=device, dtype=torch.float32) / head_width)
    angle = torch.arange(frames, device=device, dtype=torch.float32)[:, None] * inverse[None, :]
    return torch.cos(angle), torch.sin(angle)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (even, odd) of ``x`` ``(B, heads, T, head_width)`` by the frame's angles."""
    even, odd = x[..., 0::2], x[..., 1::2]
    return torch.stack([even * cos - odd * sin, even * sin + odd * cos], dim=-1).flatten(-2)


class FlowBlock(nn.Module):
    """Pre-LN block: RoPE self-attention, cross-attention to the memory, feed-forward."""

    def __init__(self, config: FlowConfig) -> None:
        super().__init__()
        width, self.heads = config.width, config.heads
        self.self_norm = nn.LayerNorm(width)
        self.self_qkv = nn.Linear(width, 3 * width)
        self.self_out = nn.Linear(width, width)
        self.cross_norm = nn.LayerNorm(width)
        self.cross_q = nn.Linear(width, width)
        self.cross_kv = nn.Linear(width, 2 * width)
        self.cross_out = nn.Linear(width, width)
        self.ff_norm = nn.LayerNorm(width)
        self.ff = nn.Sequential(
            nn.Linear(width, config.ff_multiplier * width), nn.GELU(), nn.Linear(config.ff_multiplier * width, width)
        )

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, width = x.shape
        return x.view(batch, length, self.heads, width // self.heads).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        batch, heads, length, head_width = x.shape
        return x.transpose(1, 2).reshape(batch, length, heads * head_width)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        memory_mask: torch.Tensor,
        rotary: tuple[torch.Tensor, torch.Tensor],
    ) -> torch.Tensor:
        q, k, v = (self._split(p) for p in self.self_qkv(self.self_norm(x)).chunk(3, dim=-1))
        q, k = apply_rotary(q, *rotary), apply_rotary(k, *rotary)
        x = x + self.self_out(self._merge(F.scaled_dot_product_attention(q, k, v)))
        q = self._split(self.cross_q(self.cross_norm(x)))
        k, v = (self._split(p) for p in self.cross_kv(memory).chunk(2, dim=-1))
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=memory_mask[:, None, None, :])
        x = x + self.cross_out(self._merge(attended))
        return x + self.ff(self.ff_norm(x))


class VelocityField(nn.Module):
    """``v(z_t, t | conditions)``: ``(B, T, 256)``, ``(B,)`` -> ``(B, T, 256)`` with ``T <= chunk_frames``.

    :meth:`denoise` is the network (the clean-chunk prediction); calling the module gives the
    velocity, defined for ``t < 1`` (the sampler's times are ``k / steps``).
    """

    def __init__(self, config: FlowConfig) -> None:
        super().__init__()
        self.config = config
        width = config.width
        self.input_proj = nn.Linear(config.latent_dim + config.time_dim, width)
        self.mode_embedding = nn.Embedding(len(config.modes) + 1, width)
        self.history_proj = nn.Linear(config.latent_dim, width)
        self.history_slots = nn.Parameter(0.02 * torch.randn(config.history_frames, width))
        self.memory_norm = nn.LayerNorm(width)
        self.motion_proj = nn.Linear(config.motion_dim, width)
        self.motion_gate = nn.Parameter(torch.zeros(()))
        self.blocks = nn.ModuleList(FlowBlock(config) for _ in range(config.layers))
        self.output_norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, config.latent_dim)

    def memory(self, condition: FlowCondition, batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Memory ``(B, 1 + 16, W)`` (mode token, history tokens) and its key mask ``(B, 17)`` bool."""
        cfg = self.config
        mode = condition.mode if condition.mode is not None else torch.full((batch,), cfg.null_mode, device=device)
        tokens = [self.mode_embedding(mode)[:, None]]
        valid = [torch.ones(batch, 1, dtype=torch.bool, device=device)]
        if condition.history is not None:
            history = condition.history
            if history.shape[1:] != (cfg.history_frames, cfg.latent_dim):
                raise ValueError(
                    f"history must be (B, {cfg.history_frames}, {cfg.latent_dim}), got {tuple(history.shape)}"
                )
            tokens.append(self.history_proj(history) + self.history_slots)
            given = condition.history_valid
            valid.append(given if given is not None else torch.ones(history.shape[:2], dtype=torch.bool, device=device))
        return self.memory_norm(torch.cat(tokens, dim=1)), torch.cat(valid, dim=1)

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, condition: FlowCondition) -> torch.Tensor:
        """The velocity ``(z_1_hat - z_t) / (1 - t)`` ``(B, T, 256)`` at flow times ``t < 1``."""
        return (self.denoise(z_t, t, condition) - z_t) / (1.0 - t)[:, None, None]

    def denoise(self, z_t: torch.Tensor, t: torch.Tensor, condition: FlowCondition) -> torch.Tensor:
        """The clean chunk ``z_1_hat`` ``(B, T, 256)`` predicted from the noised one at flow times ``t``."""
        cfg = self.config
        batch, frames, _ = z_t.shape
        if frames > cfg.chunk_frames:
            raise ValueError(f"a chunk holds at most {cfg.chunk_frames} frames, got {frames}")
        time = time_embedding(t, cfg.time_dim)[:, None, :].expand(batch, frames, cfg.time_dim)
        x = self.input_proj(torch.cat([z_t, time], dim=-1))
        if condition.motion is not None:
            motion = self.motion_proj(condition.motion)
            if condition.motion_valid is not None:
                motion = motion * condition.motion_valid[..., None]
            x = x + self.motion_gate * motion
        memory, memory_mask = self.memory(condition, batch, z_t.device)
        rotary = rotary_tables(frames, cfg.width // cfg.heads, cfg.rope_base, z_t.device)
        for block in self.blocks:
            x = block(x, memory, memory_mask, rotary)
        return self.head(self.output_norm(x))


def project_latents(z: torch.Tensor, radius: float) -> torch.Tensor:
    """Radial projection of every frame onto the sphere of ``radius``."""
    return project_to_sphere(z, radius, 1e-6)

"""Sampling latent trajectories: Euler integration with classifier-free guidance on the sphere.

:func:`sample_chunk` integrates ``dz/dt = v`` from Gaussian noise at ``t = 0`` to ``t = 1`` in
``steps`` Euler steps (20 by default), with the guided velocity ``v_u + w (v_c - v_u)`` (``v_u``
the unconditional model: every condition NULL; ``w = 2.5`` by default; ``w = 1`` is the
conditional model alone), and projects every frame radially onto the sphere of radius 16 after
every step. The model is read at the radius the straight interpolant has at time t,
``|z_t| = 16 sqrt((1 - t)^2 + t^2)`` (noise and latents are near-orthogonal vectors of norm 16):
training saw ``z_t`` only there (11.3 at t = 0.5), so the state on the sphere is scaled to that
radius before each step. Since the radial projection undoes any scaling, an Euler step from the
scaled state lands, once projected, where the straight path's step lands. Guidance runs as one
batched pass (conditional and unconditional stacked on the batch axis) or as two passes; both give
the same velocities.

:func:`generate_streams` builds long streams autoregressively: each 64-frame chunk is conditioned
on the last 16 frames generated before it (the first on a given history, or none).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crossbfm.errors import ConfigError
from crossbfm.flow.model import FlowCondition, VelocityField, project_latents

DEFAULT_STEPS = 20
DEFAULT_GUIDANCE = 2.5


def interpolant_radius(t: float, radius: float) -> float:
    """Norm of ``(1 - t) eps + t z_1`` for orthogonal ``eps`` and ``z_1`` of norm ``radius``."""
    return radius * math.sqrt((1.0 - t) ** 2 + t**2)


def guided_velocity(
    model: VelocityField, z: torch.Tensor, t: torch.Tensor, condition: FlowCondition, guidance: float, batched: bool
) -> torch.Tensor:
    """``v_u + guidance (v_c - v_u)``; a single conditional pass where ``guidance == 1``."""
    if guidance == 1.0:
        return model(z, t, condition)
    keep = torch.ones(len(z), dtype=torch.bool, device=z.device)
    condition = condition.dropped(keep, keep, keep, model.config.null_mode)  # explicit masks: both halves stack
    unconditional = condition.unconditional(model.config.null_mode)
    if batched:
        both = model(torch.cat([z, z]), torch.cat([t, t]), condition.stacked(unconditional))
        conditional, free = both.chunk(2)
    else:
        conditional, free = model(z, t, condition), model(z, t, unconditional)
    return free + guidance * (conditional - free)


@torch.no_grad()
def sample_chunk(
    model: VelocityField,
    noise: torch.Tensor,
    condition: FlowCondition,
    *,
    steps: int = DEFAULT_STEPS,
    guidance: float = DEFAULT_GUIDANCE,
    batched: bool = True,
    return_path: bool = False,
) -> torch.Tensor:
    """Latents ``(B, T, 256)`` from ``noise`` ``(B, T, 256)``; with ``return_path`` every step ``(steps, B, T, 256)``."""
    if steps <= 0:
        raise ConfigError(f"flow sampling steps={steps} must be positive")
    radius = model.config.radius
    z, path = project_latents(noise, radius), []
    for k in range(steps):
        t = torch.full((len(z),), k / steps, device=z.device)
        z_t = z * (interpolant_radius(k / steps, radius) / radius)
        z = project_latents(z_t + guided_velocity(model, z_t, t, condition, guidance, batched) / steps, radius)
        path.append(z)
    return torch.stack(path) if return_path else z


@dataclass(frozen=True)
class StreamRequest:
    """What one generated stream is conditioned on (any subset; ``None`` leaves it out).

    Attributes:
        mode: a behaviour the model was trained on.
        history: ``(<= 16, 256)`` latents the stream continues from (its last frames are used).
        motion: ``(>= frames, 163)`` motion features of every frame to generate.
    """

    mode: str | None = None
    history: np.ndarray | None = None
    motion: np.ndarray | None = None


@torch.no_grad()
def generate_streams(
    model: VelocityField,
    requests: Sequence[StreamRequest],
    frames: int,
    *,
    seed: int,
    steps: int = DEFAULT_STEPS,
    guidance: float = DEFAULT_GUIDANCE,
    batched: bool = True,
) -> np.ndarray:
    """``(len(requests), frames, 256)`` float32 streams, sampled together chunk after chunk.

    The noise of every chunk comes from one CPU generator seeded by ``seed``, so a stream depends
    only on the model, the requests, ``frames`` and the seed (not on the device's RNG).
    """
    cfg = model.config
    device = next(model.parameters()).device
    if frames <= 0:
        raise ConfigError(f"a generated stream needs frames > 0, got {frames}")
    count, h, hist = len(requests), cfg.chunk_frames, cfg.history_frames
    history = np.zeros((count, hist, cfg.latent_dim), np.float32)
    history_valid = np.zeros((count, hist), bool)
    for row, request in enumerate(requests):
        if request.history is not None and len(request.history):
            given = np.asarray(request.history, np.float32)[-hist:]
            history[row, hist - len(given) :] = given
            history_valid[row, hist - len(given) :] = True
        if request.motion is not None and len(request.motion) < frames:
            raise ConfigError(f"stream {row}: motion condition has {len(request.motion)} frames, {frames} requested")
    modes = torch.tensor([cfg.mode_index(r.mode) for r in requests], dtype=torch.int64, device=device)
    use_motion = any(r.motion is not None for r in requests)
    generator = torch.Generator().manual_seed(seed)
    chunks = []
    for first in range(0, frames, h):
        motion = motion_valid = None
        if use_motion:
            motion_np = np.zeros((count, h, cfg.motion_dim), np.float32)
            valid_np = np.zeros((count, h), bool)
            for row, request in enumerate(requests):
                if request.motion is not None:
                    piece = np.asarray(request.motion[first : first + h], np.float32)
                    motion_np[row, : len(piece)], valid_np[row, : len(piece)] = piece, True
            motion, motion_valid = torch.from_numpy(motion_np).to(device), torch.from_numpy(valid_np).to(device)
        condition = FlowCondition(
            mode=modes,
            history=torch.from_numpy(history).to(device),
            history_valid=torch.from_numpy(history_valid).to(device),
            motion=motion,
            motion_valid=motion_valid,
        )
        noise = torch.randn((count, h, cfg.latent_dim), generator=generator).to(device)
        chunk = sample_chunk(model, noise, condition, steps=steps, guidance=guidance, batched=batched).cpu().numpy()
        chunks.append(chunk)
        history, history_valid = chunk[:, -hist:], np.ones((count, hist), bool)
    return np.concatenate(chunks, axis=1)[:, :frames].astype(np.float32)

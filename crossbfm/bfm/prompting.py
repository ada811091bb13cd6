"""Prompting: turning backward-map outputs into the latent a tracker or policy is conditioned on.

BFM-Zero's three prompts (``../shared/README.md``):

* tracking: ``z_t = proj(B(s_{t+1}))`` (window 1); variants average B over the next ``window``
  frames or weight them by ``discount**k``;
* goal: ``z = proj(B(s_goal))`` with the goal's velocity terms zeroed;
* reward: ``z = proj(sum_i w_i r_i B(s_i))`` with ``w = softmax(temperature * r)`` over a cached
  set of states (temperature 10 in BFM-Zero).

``proj`` puts a vector on the sphere of radius sqrt(d). All functions take and return float32.
"""

from __future__ import annotations

import numpy as np

from crossbfm.bfm.base import SourceBFM
from crossbfm.errors import InputError


def project_z_np(z: np.ndarray) -> np.ndarray:
    """Rows of ``z`` (..., d) scaled to norm sqrt(d) (float32)."""
    z = np.asarray(z, dtype=np.float64)
    norm = np.linalg.norm(z, axis=-1, keepdims=True)
    if (norm == 0).any():
        raise InputError("cannot project a zero latent onto the sphere")
    return (np.sqrt(z.shape[-1]) * z / norm).astype(np.float32)


def tracking_latents(backward_latents: np.ndarray, window: int = 1, discount: float | None = None) -> np.ndarray:
    """Tracking prompts (T, d): ``z_t`` from the B of frames ``t+1 .. t+window`` (clamped at the end).

    Args:
        backward_latents: (T, d) ``B(s_t)`` of a reference motion, frame by frame.
        window: Number of upcoming frames (1 = BFM-Zero's default).
        discount: ``None`` averages the window uniformly; a value in (0, 1] weights frame
            ``t+k`` by ``discount**(k-1)``.
    """
    b = np.asarray(backward_latents, dtype=np.float64)
    if b.ndim != 2 or len(b) == 0:
        raise InputError(f"tracking needs backward latents (T, d) with T >= 1, got {b.shape}")
    if window < 1:
        raise InputError(f"tracking window must be >= 1 frame, got {window}")
    if discount is not None and not 0.0 < discount <= 1.0:
        raise InputError(f"tracking discount must be in (0, 1], got {discount}")
    weights = np.ones(window) if discount is None else discount ** np.arange(window)
    frames = np.arange(len(b))[:, None] + 1 + np.arange(window)[None, :]  # (T, window)
    upcoming = b[np.minimum(frames, len(b) - 1)]  # (T, window, d)
    return project_z_np(np.einsum("k,tkd->td", weights / weights.sum(), upcoming))


def goal_latent(source: SourceBFM, goal_obs: np.ndarray) -> np.ndarray:
    """Goal prompt (d,) of one observation (obs_dim,), or (N, d) of several, velocities zeroed."""
    obs = np.array(goal_obs, dtype=np.float32)
    single = obs.ndim == 1
    obs = obs.reshape(-1, obs.shape[-1])
    obs[:, source.velocity_mask()] = 0.0
    z = source.backward(obs)
    return z[0] if single else z


def reward_latent(backward_latents: np.ndarray, rewards: np.ndarray, temperature: float = 10.0) -> np.ndarray:
    """Reward prompt (d,) from cached states' B (N, d) and their rewards (N,)."""
    b = np.asarray(backward_latents, dtype=np.float64)
    r = np.asarray(rewards, dtype=np.float64)
    if b.ndim != 2 or r.shape != (len(b),) or len(b) == 0:
        raise InputError(f"reward prompting needs B (N, d) and rewards (N,), got {b.shape} and {r.shape}")
    if not np.isfinite(r).all():
        raise InputError(f"reward prompting got non-finite rewards at state {int(np.argmax(~np.isfinite(r)))}")
    logits = temperature * r
    weights = np.exp(logits - logits.max())
    weights /= weights.sum()
    return project_z_np((weights * r) @ b)

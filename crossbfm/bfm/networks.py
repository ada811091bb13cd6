"""Torch modules of the backward map B and the forward map F, laid out like BFM-Zero's checkpoint.

:class:`BackwardModel`'s ``state_dict`` keys are BFM-Zero's own
(``_backward_map.net.{0,1,3}.*``, ``_obs_normalizer._normalizers.{state,privileged_state}._normalizer.*``),
so a BFM-Zero ``model.safetensors`` loads into it directly and the toolkit's trained model is
saved in the same layout.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from crossbfm.bfm.g1_obs import PRIVILEGED_DIM, STATE_DIM


def project_z(z: torch.Tensor) -> torch.Tensor:
    """Latents (..., d) onto the sphere of radius sqrt(d) (BFM-Zero's ``project_z``)."""
    return math.sqrt(z.shape[-1]) * nn.functional.normalize(z, dim=-1)


class _BlockNormalizer(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self._normalizer = nn.BatchNorm1d(dim, affine=False, momentum=0.01)


class ObservationNormalizer(nn.Module):
    """Per-block BatchNorm1d(affine=False); in eval mode ``(x - running_mean) / sqrt(running_var + eps)``."""

    def __init__(self, state_dim: int = STATE_DIM, privileged_dim: int = PRIVILEGED_DIM):
        super().__init__()
        self.state_dim = state_dim
        self._normalizers = nn.ModuleDict(
            {"state": _BlockNormalizer(state_dim), "privileged_state": _BlockNormalizer(privileged_dim)}
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        state = self._normalizers["state"]._normalizer(obs[..., : self.state_dim])
        privileged = self._normalizers["privileged_state"]._normalizer(obs[..., self.state_dim :])
        return torch.cat([state, privileged], dim=-1)

    @torch.no_grad()
    def set_statistics(self, obs: torch.Tensor) -> None:
        """Set running mean/variance to the exact statistics of ``obs`` (N, 527) (unbiased variance)."""
        for name, block in (("state", obs[:, : self.state_dim]), ("privileged_state", obs[:, self.state_dim :])):
            norm = self._normalizers[name]._normalizer
            norm.running_mean.copy_(block.mean(dim=0))
            norm.running_var.copy_(block.var(dim=0, unbiased=True))
            norm.num_batches_tracked.fill_(1)


class BackwardMap(nn.Module):
    """Linear(in -> hidden) -> LayerNorm -> Tanh -> Linear(hidden -> d) -> sqrt(d) * normalize."""

    def __init__(self, obs_dim: int, hidden_dim: int, z_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh(), nn.Linear(hidden_dim, z_dim)
        )

    def forward(self, normalized_obs: torch.Tensor) -> torch.Tensor:
        return project_z(self.net(normalized_obs))


class BackwardModel(nn.Module):
    """Normaliser + backward map: raw observations (N, 527) -> latents (N, d) on the sqrt(d) sphere."""

    def __init__(self, obs_dim: int = STATE_DIM + PRIVILEGED_DIM, hidden_dim: int = 256, z_dim: int = 256):
        super().__init__()
        self.z_dim = z_dim
        self._obs_normalizer = ObservationNormalizer(STATE_DIM, obs_dim - STATE_DIM)
        self._backward_map = BackwardMap(obs_dim, hidden_dim, z_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self._backward_map(self._obs_normalizer(obs))


class ForwardMap(nn.Module):
    """F(s) (N, d) of the corpus' own behaviour policy: Linear -> LayerNorm -> Tanh -> (Linear -> ReLU)* -> Linear."""

    def __init__(self, obs_dim: int, hidden_dim: int, z_dim: int, hidden_layers: int = 2):
        super().__init__()
        layers: list[nn.Module] = [nn.Linear(obs_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh()]
        for _ in range(hidden_layers - 1):
            layers += [nn.Linear(hidden_dim, hidden_dim), nn.ReLU()]
        layers.append(nn.Linear(hidden_dim, z_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, normalized_obs: torch.Tensor) -> torch.Tensor:
        return self.net(normalized_obs)

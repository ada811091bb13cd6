"""The source-BFM interface: a backward map B whose latents define the shared behaviour space.

A source model pairs an observation builder for its robot (motion -> B input) with the backward
map itself (B input -> latent on the sphere of radius sqrt(d)). Labels, prompting and the encoder's
regression targets only talk to this interface, so the embedded ``fb-offline`` model and a
BFM-Zero checkpoint are interchangeable.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from crossbfm.bfm.g1_obs import OBS_BLOCKS, VELOCITY_BLOCKS, G1ObservationBuilder
from crossbfm.errors import InputError

BACKWARD_CHUNK_ROWS = 4096  # fixed evaluation chunk: identical inputs give identical bytes


class SourceBFM(ABC):
    """A frozen source model: ``backward(obs) -> z`` plus the observation builder of its robot."""

    name: str
    z_dim: int
    builder: G1ObservationBuilder

    @abstractmethod
    def backward(self, obs: np.ndarray) -> np.ndarray:
        """Latents (N, d) float32 with norm sqrt(d) of observations (N, obs_dim)."""

    def motion_latents(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """B of every frame of a motion: (T, d) float32 from qpos (T, nq) / qvel (T, nv)."""
        return self.backward(self.builder.build(qpos, qvel))

    def velocity_mask(self) -> np.ndarray:
        """(obs_dim,) bool, True on the velocity terms (zeroed for goal prompts)."""
        mask = np.zeros(self.builder.obs_dim, dtype=bool)
        for block in VELOCITY_BLOCKS:
            mask[OBS_BLOCKS[block]] = True
        return mask


class TorchBackwardSource(SourceBFM):
    """A :class:`SourceBFM` evaluating a :class:`crossbfm.bfm.networks.BackwardModel` on CPU."""

    def __init__(self, name: str, model, builder: G1ObservationBuilder, threads: int = 1):
        self.name = name
        self.threads = threads
        self.model = model.eval()
        self.z_dim = int(model.z_dim)
        self.builder = builder

    def backward(self, obs: np.ndarray) -> np.ndarray:
        import torch

        from crossbfm.determinism import DeterministicTorch

        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.builder.obs_dim:
            raise InputError(f"{self.name}: B input must be (N, {self.builder.obs_dim}), got {obs.shape}")
        out = np.empty((len(obs), self.z_dim), dtype=np.float32)
        with torch.no_grad(), DeterministicTorch(self.threads):
            for start in range(0, len(obs), BACKWARD_CHUNK_ROWS):
                chunk = torch.from_numpy(obs[start : start + BACKWARD_CHUNK_ROWS])
                out[start : start + len(chunk)] = self.model(chunk).numpy()
        return out

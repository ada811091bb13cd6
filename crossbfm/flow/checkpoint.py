"""``flow.safetensors``: the velocity field's weights, its :class:`FlowConfig` as JSON metadata."""

from __future__ import annotations

from pathlib import Path

import torch

from crossbfm.encoder.checkpoint import atomic_save_tensors, read_tensors
from crossbfm.errors import InputError
from crossbfm.flow.model import FlowConfig, VelocityField


def save_flow(model: VelocityField, path: Path) -> None:
    """Write the weights and configuration of ``model`` to ``path`` (atomically)."""
    atomic_save_tensors(model.state_dict(), {"config": model.config.to_json()}, path)


def load_flow(path: Path, device: str | torch.device = "cpu") -> VelocityField:
    """Rebuild the velocity field saved by :func:`save_flow` (in eval mode)."""
    tensors, metadata = read_tensors(path)
    if "config" not in metadata:
        raise InputError(f"{path}: no flow model configuration in the metadata")
    model = VelocityField(FlowConfig.from_json(metadata["config"]))
    model.load_state_dict(tensors)
    return model.to(device).eval()

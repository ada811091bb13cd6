"""``flow.safetensors``: the velocity field's weights, its :class:`FlowConfig` as JSON metadata."""

from __future__ import annotations

from pathlib import Path

import torch

from crossbfm.encoder.checkpoint import load_configured, save_configured
from crossbfm.flow.model import FlowConfig, VelocityField


def save_flow(model: VelocityField, path: Path) -> None:
    """Write the weights and configuration of ``model`` to ``path`` (atomically)."""
    save_configured(model, path)


def load_flow(path: Path, device: str | torch.device = "cpu") -> VelocityField:
    """Rebuild the velocity field saved by :func:`save_flow` (in eval mode)."""
    return load_configured(path, VelocityField, FlowConfig, device)

"""Encoder files in safetensors: the trained weights, and the resumable training state.

* ``encoder.safetensors``: model weights, the :class:`EncoderConfig` as JSON metadata.
* training checkpoint: weights (``model.*``), AdamW moments and step counts (``optim.<i>.*``),
  metadata with the finished epoch, the curve so far and both configurations (a resume with a
  different configuration is refused).

Every write goes to a temporary file first and is renamed into place.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig
from crossbfm.errors import InputError


def atomic_save_tensors(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str], path: Path) -> None:
    """``tensors`` (moved to the CPU) and string ``metadata`` to ``path`` through a temporary file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in tensors.items()},
        str(tmp),
        metadata=dict(metadata),
    )
    os.replace(tmp, path)


def read_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata of a safetensors file; an unreadable file is an :class:`InputError` naming it."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        return load_file(str(path)), metadata
    except (SafetensorError, OSError) as error:
        raise InputError(f"{path}: not a readable safetensors file ({error})") from error


def save_encoder(model: CrossEmbodimentEncoder, path: Path) -> None:
    """Write the weights and configuration of ``model`` to ``path``."""
    atomic_save_tensors(model.state_dict(), {"config": model.config.to_json()}, path)


def load_encoder(path: Path, device: str | torch.device = "cpu") -> CrossEmbodimentEncoder:
    """Rebuild the encoder saved by :func:`save_encoder` (in eval mode)."""
    tensors, metadata = read_tensors(path)
    if "config" not in metadata:
        raise InputError(f"{path}: no encoder configuration in the metadata")
    model = CrossEmbodimentEncoder(EncoderConfig.from_json(metadata["config"]))
    model.load_state_dict(tensors)
    return model.to(device).eval()


def save_training_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    epoch: int,
    history: list[dict[str, Any]],
    configs: Mapping[str, str],
) -> None:
    """Everything needed to continue training after ``epoch`` finished epochs."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    for index, state in optimizer.state_dict()["state"].items():
        tensors.update({f"optim.{index}.{k}": v for k, v in state.items()})
    metadata = {"epoch": str(epoch), "history": json.dumps(history, sort_keys=True), **configs}
    atomic_save_tensors(tensors, metadata, path)


def load_training_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    configs: Mapping[str, str],
) -> tuple[int, list[dict[str, Any]]]:
    """Restore ``model`` and ``optimizer`` in place; return (finished epochs, history)."""
    tensors, metadata = read_tensors(path)
    for key, expected in configs.items():
        if metadata.get(key) != expected:
            raise InputError(
                f"{path}: training checkpoint was written with {key}={metadata.get(key)}, "
                f"this run has {expected}; remove the checkpoint to start over"
            )
    device = next(model.parameters()).device
    model.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value if name == "step" else value.to(device)
    optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})
    return int(metadata["epoch"]), json.loads(metadata["history"])

"""Encoder files in safetensors: the trained weights, and the resumable training state.

* ``encoder.safetensors``: model weights, the :class:`EncoderConfig` as JSON metadata
  (:func:`save_configured` / :func:`load_configured`, which the flow model's file uses too).
* training checkpoint: weights (``model.*``), AdamW moments and step counts (``optim.<i>.*``),
  metadata with the finished epoch, the curve so far and both configurations (a resume with a
  different configuration is refused).

Every write goes to a temporary file first and is renamed into place.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig
from crossbfm.errors import InputError

ModelT = TypeVar("ModelT", bound=torch.nn.Module)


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


class ConfiguredModel(Protocol):
    """A module built from a frozen configuration that writes itself as JSON (``config.to_json()``)."""

    config: Any

    def state_dict(self) -> dict[str, torch.Tensor]: ...


def save_configured(model: ConfiguredModel, path: Path) -> None:
    """The weights of ``model`` with its configuration as the ``config`` metadata, to ``path``."""
    atomic_save_tensors(model.state_dict(), {"config": model.config.to_json()}, path)


def load_configured(
    path: Path, model_class: Callable[[Any], ModelT], config_class: Any, device: str | torch.device
) -> ModelT:
    """``model_class(config_class.from_json(config))`` with the weights saved by :func:`save_configured`, in eval mode."""
    tensors, metadata = read_tensors(path)
    not_this = f"{path}: not a {model_class.__name__} file"
    if "config" not in metadata:
        raise InputError(f"{not_this} (no {config_class.__name__} in the metadata)")
    try:
        config = config_class.from_json(metadata["config"])
    except (TypeError, KeyError, ValueError) as error:
        raise InputError(f"{not_this} (its configuration is no {config_class.__name__}: {error})") from error
    model = model_class(config)
    model.load_state_dict(tensors)
    return model.to(device).eval()


def save_encoder(model: CrossEmbodimentEncoder, path: Path) -> None:
    """Write the weights and configuration of ``model`` to ``path``."""
    save_configured(model, path)


def load_encoder(path: Path, device: str | torch.device = "cpu") -> CrossEmbodimentEncoder:
    """Rebuild the encoder saved by :func:`save_encoder` (in eval mode)."""
    return load_configured(path, CrossEmbodimentEncoder, EncoderConfig, device)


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

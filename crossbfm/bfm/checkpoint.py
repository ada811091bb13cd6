"""Backward-map checkpoints in BFM-Zero's release layout.

Layout (what ``checkpoint`` may point at, from the most to the least specific)::

    <release>/model/checkpoint/model/model.safetensors   (+ config.json, init_kwargs.json)
    <folder>/model.safetensors                           (+ config.json, init_kwargs.json)
    <folder>/model.safetensors itself

Only the backward map and the observation normaliser are read (keys
``_backward_map.net.{0,1,3}.{weight,bias}`` and
``_obs_normalizer._normalizers.{state,privileged_state}._normalizer.{running_mean,running_var,num_batches_tracked}``);
the rest of a BFM-Zero checkpoint (forward map, actor, critics) is ignored.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from crossbfm.bfm.g1_obs import OBS_DIM
from crossbfm.errors import InputError

WEIGHTS_FILE = "model.safetensors"
RELEASE_SUBDIR = ("model", "checkpoint", "model")
BACKWARD_KEYS = tuple(f"_backward_map.net.{i}.{p}" for i in (0, 1, 3) for p in ("weight", "bias"))
NORMALIZER_KEYS = tuple(
    f"_obs_normalizer._normalizers.{block}._normalizer.{stat}"
    for block in ("state", "privileged_state")
    for stat in ("running_mean", "running_var", "num_batches_tracked")
)


def resolve_checkpoint_file(path: str | Path) -> Path:
    """The ``model.safetensors`` file a checkpoint path refers to (see the module docstring)."""
    path = Path(path)
    candidates = (
        [path] if path.suffix == ".safetensors" else [path.joinpath(*RELEASE_SUBDIR, WEIGHTS_FILE), path / WEIGHTS_FILE]
    )
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise InputError(f"no BFM checkpoint at {path}: looked for {', '.join(str(c) for c in candidates)}")


def _find_key(value: Any, key: str) -> Any:
    if isinstance(value, Mapping):
        if key in value:
            return value[key]
        for item in value.values():
            found = _find_key(item, key)
            if found is not None:
                return found
    return None


def load_backward_model(path: str | Path):
    """``(BackwardModel, checkpoint file)`` from a checkpoint in BFM-Zero's layout."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from crossbfm.bfm.networks import BackwardModel

    file = resolve_checkpoint_file(path)
    try:
        tensors = load_file(str(file))
    except (SafetensorError, OSError) as exc:
        raise InputError(f"{file}: not a readable safetensors file: {exc}") from None
    missing = [k for k in BACKWARD_KEYS + NORMALIZER_KEYS if k not in tensors]
    if missing:
        raise InputError(f"{file}: missing backward-map keys {missing}; present (first 10): {sorted(tensors)[:10]}")
    hidden_dim, obs_dim = tensors["_backward_map.net.0.weight"].shape
    z_dim = tensors["_backward_map.net.3.weight"].shape[0]
    if obs_dim != OBS_DIM:
        raise InputError(f"{file}: backward map takes {obs_dim}-d input, the G1 observation is {OBS_DIM}-d")
    for name in ("config.json", "init_kwargs.json"):
        config_file = file.with_name(name)
        if not config_file.is_file():
            continue
        try:
            declared = _find_key(json.loads(config_file.read_text()), "z_dim")
        except json.JSONDecodeError as exc:
            raise InputError(f"{config_file}: invalid JSON: {exc}") from None
        if declared is not None and int(declared) != z_dim:
            raise InputError(f"{config_file}: z_dim {declared} disagrees with the weights' {z_dim}")
    model = BackwardModel(obs_dim=obs_dim, hidden_dim=hidden_dim, z_dim=z_dim)
    expected = model.state_dict()
    for key in BACKWARD_KEYS + NORMALIZER_KEYS:
        if tuple(tensors[key].shape) != tuple(expected[key].shape):
            raise InputError(
                f"{file}: {key} has shape {tuple(tensors[key].shape)}, expected {tuple(expected[key].shape)}"
            )
    model.load_state_dict({k: tensors[k] for k in BACKWARD_KEYS + NORMALIZER_KEYS})
    return model.eval(), file


def save_backward_model(model, folder: Path, config: Mapping[str, Any]) -> Path:
    """Write ``model.safetensors`` + ``config.json`` + ``init_kwargs.json`` into ``folder``."""
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(folder / WEIGHTS_FILE), metadata={"format": "pt"})
    init_kwargs = {"obs_dim": OBS_DIM, "hidden_dim": int(state[BACKWARD_KEYS[0]].shape[0]), "z_dim": int(model.z_dim)}
    (folder / "init_kwargs.json").write_text(json.dumps(init_kwargs, sort_keys=True, indent=1) + "\n")
    (folder / "config.json").write_text(json.dumps(dict(config), sort_keys=True, indent=1) + "\n")
    return folder / WEIGHTS_FILE

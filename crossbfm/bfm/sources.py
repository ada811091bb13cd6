"""Source models by name: ``fb-offline`` (trained in the toolkit, the default) and ``bfm-zero``."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from crossbfm.bfm.base import TorchBackwardSource
from crossbfm.bfm.g1_obs import G1ObservationBuilder, G1ObservationConfig
from crossbfm.errors import ConfigError

SourceName = Literal["fb-offline", "bfm-zero"]
SOURCE_NAMES: tuple[str, ...] = ("fb-offline", "bfm-zero")


def load_source(
    name: SourceName, checkpoint: str | Path, obs_config: G1ObservationConfig | None = None, threads: int = 1
) -> TorchBackwardSource:
    """A source model from a checkpoint in BFM-Zero's layout (see :mod:`crossbfm.bfm.checkpoint`).

    ``fb-offline`` checkpoints are what :func:`crossbfm.bfm.fb_offline.train_fb` saved;
    ``bfm-zero`` ones come from the BFM-Zero release. Both run on the G1 observation builder.
    """
    from crossbfm.bfm.checkpoint import load_backward_model

    if name not in SOURCE_NAMES:
        raise ConfigError(f"unknown source model {name!r}; choices: {list(SOURCE_NAMES)}")
    model, _ = load_backward_model(checkpoint)
    return TorchBackwardSource(name, model, G1ObservationBuilder(obs_config), threads=threads)

"""Source behaviour foundation models: the backward map B that defines the latent space.

* :mod:`~crossbfm.bfm.g1_obs` -- BFM-Zero's 527-d B input built from G1 motion;
* :mod:`~crossbfm.bfm.base` -- the :class:`SourceBFM` interface;
* :mod:`~crossbfm.bfm.sources` -- ``fb-offline`` (trained here, :mod:`~crossbfm.bfm.fb_offline`) and
  ``bfm-zero`` (a release checkpoint, :mod:`~crossbfm.bfm.checkpoint`);
* :mod:`~crossbfm.bfm.prompting` -- tracking / goal / reward latents;
* :mod:`~crossbfm.bfm.labels_io` -- the per-clip ``labels.mcap``.

Torch loads only when a model is built or evaluated.
"""

from crossbfm.bfm.base import SourceBFM
from crossbfm.bfm.g1_obs import OBS_BLOCKS, OBS_DIM, G1ObservationBuilder, G1ObservationConfig, resample_motion
from crossbfm.bfm.labels_io import read_latent_labels
from crossbfm.bfm.prompting import goal_latent, reward_latent, tracking_latents
from crossbfm.bfm.sources import SOURCE_NAMES, load_source

__all__ = [
    "OBS_BLOCKS",
    "OBS_DIM",
    "SOURCE_NAMES",
    "G1ObservationBuilder",
    "G1ObservationConfig",
    "SourceBFM",
    "goal_latent",
    "load_source",
    "read_latent_labels",
    "resample_motion",
    "reward_latent",
    "tracking_latents",
]

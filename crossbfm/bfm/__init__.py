"""Source behaviour foundation models: the backward map B that defines the latent space.

* :mod:`~crossbfm.bfm.g1_obs` -- BFM-Zero's 527-d B input built from G1 motion;
* :mod:`~crossbfm.bfm.base` -- the :class:`SourceBFM` interface;
* :mod:`~crossbfm.bfm.sources` -- ``fb-offline`` (trained here, :mod:`~crossbfm.bfm.fb_offline`) and
  ``bfm-zero`` (a release checkpoint, :mod:`~crossbfm.bfm.checkpoint`);
* :mod:`~crossbfm.bfm.prompting` -- tracking / goal / reward latents;
* :mod:`~crossbfm.bfm.labels_io` -- the per-clip ``labels.mcap``.

Torch loads only when a model is built or evaluated.
"""

import lazy_loader

# Loaded on first use: the label stage's module (imported to plan any run) reads only configs.
__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "base": ["SourceBFM"],
        "g1_obs": ["OBS_BLOCKS", "OBS_DIM", "G1ObservationBuilder", "G1ObservationConfig", "resample_motion"],
        "labels_io": ["read_latent_labels"],
        "prompting": ["goal_latent", "reward_latent", "tracking_latents"],
        "sources": ["SOURCE_NAMES", "load_source"],
    },
)

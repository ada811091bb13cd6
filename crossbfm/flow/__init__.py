"""The latent generator: a conditional rectified-flow model over chunks of the shared latent space.

* :mod:`~crossbfm.flow.model` -- the velocity-field transformer and its conditions;
* :mod:`~crossbfm.flow.dataset` -- the corpus of latents, motion features and modes; chunk sampling;
* :mod:`~crossbfm.flow.train` -- masked conditional flow matching, resumable;
* :mod:`~crossbfm.flow.sampling` -- Euler sampling with guidance on the sphere, long streams;
* :mod:`~crossbfm.flow.evaluate` -- held-out distribution checks against baselines;
* :mod:`~crossbfm.flow.checkpoint`, :mod:`~crossbfm.flow.run` -- the stage unit's files.
"""

import lazy_loader

# Loaded on first use (torch): the CLI imports this package to register `generate`.
__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "checkpoint": ["load_flow", "save_flow"],
        "dataset": ["ChunkSampler", "FlowCorpus", "clip_mode"],
        "model": ["FlowCondition", "FlowConfig", "VelocityField"],
        "sampling": ["StreamRequest", "generate_streams", "sample_chunk"],
    },
)

"""The latent generator: a conditional rectified-flow model over chunks of the shared latent space.

* :mod:`~crossbfm.flow.model` -- the velocity-field transformer and its conditions;
* :mod:`~crossbfm.flow.dataset` -- the corpus of latents, motion features and modes; chunk sampling;
* :mod:`~crossbfm.flow.train` -- masked conditional flow matching, resumable;
* :mod:`~crossbfm.flow.sampling` -- Euler sampling with guidance on the sphere, long streams;
* :mod:`~crossbfm.flow.evaluate` -- held-out distribution checks against baselines;
* :mod:`~crossbfm.flow.checkpoint`, :mod:`~crossbfm.flow.run` -- the stage unit's files.
"""

from crossbfm.flow.checkpoint import load_flow, save_flow
from crossbfm.flow.dataset import ChunkSampler, FlowCorpus, clip_mode
from crossbfm.flow.model import FlowCondition, FlowConfig, VelocityField
from crossbfm.flow.sampling import StreamRequest, generate_streams, sample_chunk

__all__ = [
    "ChunkSampler",
    "FlowCondition",
    "FlowConfig",
    "FlowCorpus",
    "StreamRequest",
    "VelocityField",
    "clip_mode",
    "generate_streams",
    "load_flow",
    "sample_chunk",
    "save_flow",
]

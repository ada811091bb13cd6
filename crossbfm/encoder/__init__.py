"""Cross-embodiment encoder: canonical 163-d frames of any robot -> the G1 source BFM's latent space.

Public API (heavy: imports torch; stage modules import it inside their methods):

* :class:`EncoderConfig`, :class:`CrossEmbodimentEncoder`, :func:`parameter_count` — the model;
* :class:`EncoderCorpus`, :class:`ClipSpan`, :class:`MultiRobotWindowDataset` — the data;
* :class:`TrainConfig`, :func:`train_encoder` — resumable, seeded distillation;
* :func:`evaluate_encoder`, :func:`latent_metrics` — alignment / agreement and random baselines;
* :func:`encode_sequence`, :class:`StreamingEncoder` — whole-clip and frame-by-frame inference;
* :func:`plan_variants`, :func:`scaling_spans`, :func:`run_variant` — the paper's variants;
* :func:`save_encoder`, :func:`load_encoder` — ``encoder.safetensors``.
"""

import lazy_loader

# Loaded on first use (torch, MCAP): planning a run may import this package's light modules.
__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "checkpoint": ["load_encoder", "save_encoder"],
        "dataset": ["ClipSpan", "EncoderCorpus", "MultiRobotWindowDataset", "WindowBatch"],
        "metrics": ["evaluate_encoder", "latent_metrics", "mean_cosine", "predict_clips"],
        "model": ["CrossEmbodimentEncoder", "EncoderConfig", "parameter_count"],
        "run": ["run_variant"],
        "streaming": ["StreamingEncoder", "encode_sequence"],
        "train": ["TrainConfig", "TrainResult", "train_encoder"],
        "variants": ["VariantSpec", "plan_variants", "scaling_spans"],
    },
)

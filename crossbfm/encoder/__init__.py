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

from crossbfm.encoder.checkpoint import load_encoder, save_encoder
from crossbfm.encoder.dataset import ClipSpan, EncoderCorpus, MultiRobotWindowDataset, WindowBatch
from crossbfm.encoder.metrics import evaluate_encoder, latent_metrics, mean_cosine, predict_clips
from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig, parameter_count
from crossbfm.encoder.run import run_variant
from crossbfm.encoder.streaming import StreamingEncoder, encode_sequence
from crossbfm.encoder.train import TrainConfig, TrainResult, train_encoder
from crossbfm.encoder.variants import VariantSpec, plan_variants, scaling_spans

__all__ = [
    "ClipSpan",
    "CrossEmbodimentEncoder",
    "EncoderConfig",
    "EncoderCorpus",
    "MultiRobotWindowDataset",
    "StreamingEncoder",
    "TrainConfig",
    "TrainResult",
    "VariantSpec",
    "WindowBatch",
    "encode_sequence",
    "evaluate_encoder",
    "latent_metrics",
    "load_encoder",
    "mean_cosine",
    "parameter_count",
    "plan_variants",
    "predict_clips",
    "run_variant",
    "save_encoder",
    "scaling_spans",
    "train_encoder",
]

"""Scoring one grid point of the corruption sweep, in the deployment and the training regime.

* Deployment: the trained encoder (the encoder stage's ``unified`` variant) is fed the corrupted
  robot's corrupted validation clips (:func:`deploy_point`).
* Training: the encoder is retrained, with the encoder stage's configuration, on the corpus in
  which the one robot's clips (training and validation) are corrupted and the others are clean,
  then scored on the corrupted validation clips as well (the robot keeps its faulty retargeter),
  on that robot's clean clips and on the other robots (:func:`train_point`).

Scores (validation clips, every frame): ``alignment`` (mean cosine of the prediction to the G1
label z* at zero phase) and its random-latent baseline (:func:`crossbfm.encoder.latent_metrics`),
and the phase scans (:func:`crossbfm.align.phase.phase_scan_clips`): each clip's own offset delta
maximising the mean cosine of prediction ``t`` to label ``t + delta``, and ``phase_cosine``, the
mean cosine once every clip is back-shifted by its own offset (the paper's recovery of per-clip
timing errors); the single offset of the whole corpus and the cosine there as the global
columns; and how many clips' injected offsets the per-clip scan found back exactly.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crossbfm.align.phase import CorpusPhase, phase_scan_clips
from crossbfm.encoder.dataset import EncoderCorpus
from crossbfm.encoder.metrics import latent_metrics, mean_cosine
from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig
from crossbfm.encoder.streaming import encode_sequence
from crossbfm.encoder.train import TrainConfig, train_encoder
from crossbfm.sweeps.corruptions import (
    Corruption,
    clip_offset_frames,
    corrupt_clip,
    joint_bias_vector,
    joint_present_mask,
)


def corrupt_corpus(
    corpus: EncoderCorpus, robot: str, corruption: Corruption, *, seed: int, fps_hz: float, bias_rms_rad: float
) -> EncoderCorpus:
    """The corpus with every clip of ``robot`` corrupted (labels and other robots untouched)."""
    clips = corpus.train_clips + corpus.validation_clips
    bias_rad = None
    if corruption.kind == "bias":
        bias_rad = joint_bias_vector(joint_present_mask(corpus.features[robot][clips[0]]), bias_rms_rad, seed)
    corrupted = {
        clip: corrupt_clip(
            corpus.features[robot][clip], corruption, clip=clip, seed=seed, fps_hz=fps_hz, bias_rad=bias_rad
        )
        for clip in clips
    }
    features = {**corpus.features, robot: corrupted}
    return EncoderCorpus(features, corpus.labels, corpus.train_clips, corpus.validation_clips)


def score_robot(
    model: CrossEmbodimentEncoder,
    corpus: EncoderCorpus,
    robot: str,
    *,
    context_frames: int,
    max_phase_offset: int,
    seed: int,
) -> dict[str, Any]:
    """Alignment, random baseline and phase scans of ``robot`` on the validation clips of ``corpus``."""
    clips = corpus.validation_clips
    predicted = [encode_sequence(model, corpus.features[robot][c], context_frames=context_frames) for c in clips]
    labels = [corpus.labels[c] for c in clips]
    tables = latent_metrics({robot: np.concatenate(predicted)}, np.concatenate(labels), seed=seed)
    return {
        "alignment": tables["alignment"][robot],
        "alignment_random": tables["alignment_random"][robot],
        **phase_metrics(clips, phase_scan_clips(predicted, labels, max_phase_offset)),
    }


def phase_metrics(clips: Sequence[str], phase: CorpusPhase) -> dict[str, Any]:
    """The point's phase figures: per-clip recovery (the headline ``phase_cosine``) and the global scan."""
    return {
        "phase_cosine": phase.cosine_per_clip,
        "phase_offset_global_frames": phase.offset_global,
        "phase_cosine_global": phase.cosine_global,
        "clip_phase_offsets": dict(zip(clips, phase.clip_offsets, strict=True)),
        "clip_phase_cosines": dict(zip(clips, phase.clip_cosines, strict=True)),
    }


def injected_offsets(corruption: Corruption, clips: Sequence[str], seed: int) -> dict[str, int]:
    """The timing offset [frames] each clip's input received: 0 for the joint corruptions and
    ``clean``, delta for ``shift``, the clip's own draw for ``clip_offset``."""
    if corruption.kind == "clip_offset":
        return {c: clip_offset_frames(seed, c, int(corruption.magnitude)) for c in clips}
    delta = int(corruption.magnitude) if corruption.kind == "shift" else 0
    return {c: delta for c in clips}


def _offset_recovery(scores: Mapping[str, Any], corruption: Corruption, seed: int) -> dict[str, Any]:
    """The offset each validation clip received and how many clips the per-clip scan found back exactly."""
    found = scores["clip_phase_offsets"]
    injected = injected_offsets(corruption, list(found), seed)
    return {
        "clip_offsets_injected": injected,
        "clips_recovered": sum(found[c] == injected[c] for c in found),
        "clips": len(found),
    }


def deploy_point(
    model: CrossEmbodimentEncoder,
    corpus: EncoderCorpus,
    robot: str,
    corruption: Corruption,
    *,
    context_frames: int,
    max_phase_offset: int,
    seed: int,
    fps_hz: float,
    bias_rms_rad: float,
) -> dict[str, Any]:
    """Metrics of the trained ``model`` fed ``robot``'s corrupted validation clips."""
    corrupted = corrupt_corpus(corpus, robot, corruption, seed=seed, fps_hz=fps_hz, bias_rms_rad=bias_rms_rad)
    scores = score_robot(
        model, corrupted, robot, context_frames=context_frames, max_phase_offset=max_phase_offset, seed=seed
    )
    return {**scores, **_offset_recovery(scores, corruption, seed)}


def train_point(
    corpus: EncoderCorpus,
    robot: str,
    corruption: Corruption,
    *,
    model_config: EncoderConfig,
    train_config: TrainConfig,
    train_robots: Sequence[str],
    run_dir: Path,
    max_phase_offset: int,
    seed: int,
    fps_hz: float,
    bias_rms_rad: float,
    progress: bool = False,
) -> tuple[CrossEmbodimentEncoder, dict[str, Any]]:
    """Retrain on the corpus with ``robot`` corrupted; return the model and its metrics."""
    corrupted = corrupt_corpus(corpus, robot, corruption, seed=seed, fps_hz=fps_hz, bias_rms_rad=bias_rms_rad)
    result = train_encoder(
        corrupted,
        model_config,
        train_config,
        run_dir,
        train_robots=train_robots,
        eval_robots=train_robots,
        progress=progress,
    )
    model = result.model.cpu()
    context = train_config.context_frames
    scores = score_robot(model, corrupted, robot, context_frames=context, max_phase_offset=max_phase_offset, seed=seed)
    clean_input = score_robot(
        model, corpus, robot, context_frames=context, max_phase_offset=max_phase_offset, seed=seed
    )
    others = {r: _alignment(model, corpus, r, context) for r in train_robots if r != robot}
    metrics = {
        **scores,
        **_offset_recovery(scores, corruption, seed),
        "alignment_clean_input": clean_input["alignment"],
        "alignment_others": others,
        "alignment_others_mean": float(np.mean(list(others.values()))) if others else None,
        "train_loss": result.history[-1]["train_loss"],
    }
    return model, metrics


def _alignment(model: CrossEmbodimentEncoder, corpus: EncoderCorpus, robot: str, context_frames: int) -> float:
    clips = corpus.validation_clips
    predicted = np.concatenate(
        [encode_sequence(model, corpus.features[robot][c], context_frames=context_frames) for c in clips]
    )
    return mean_cosine(predicted, np.concatenate([corpus.labels[c] for c in clips]))

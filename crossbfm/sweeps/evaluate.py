"""Scoring one grid point of the corruption sweep, in the deployment and the training regime.

* Deployment: the trained encoder (the encoder stage's ``unified`` variant) is fed the corrupted
  robot's corrupted validation clips (:func:`deploy_point`).
* Training: the encoder is retrained, with the encoder stage's configuration, on the corpus in
  which the one robot's clips (training and validation) are corrupted and the others are clean,
  then scored on the corrupted validation clips as well (the robot keeps its faulty retargeter),
  on that robot's clean clips and on the other robots (:func:`train_point`).

Scores (validation clips, every frame): ``alignment`` (mean cosine of the prediction to the G1
label z* at zero phase) and its random-latent baseline (:func:`crossbfm.encoder.latent_metrics`),
and the phase scan: the offset delta maximising the frame-weighted mean cosine of prediction
``t`` to label ``t + delta`` over all validation clips, the cosine there, and each clip's own best
offset (:func:`phase_scan_clips`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crossbfm.align.phase import phase_scan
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


def phase_scan_clips(
    predicted: Sequence[np.ndarray], labels: Sequence[np.ndarray], max_offset: int
) -> tuple[int, float, list[int]]:
    """Phase scan over several clips: ``(best delta, its cosine, [each clip's best delta])``.

    The corpus curve is the mean of the clips' curves weighted by their overlap ``T - |delta|``;
    ties go to the smallest ``|delta|`` as in :func:`crossbfm.align.phase.phase_scan`.
    """
    totals: dict[int, float] = {}
    weights: dict[int, int] = {}
    per_clip = []
    for a, b in zip(predicted, labels, strict=True):
        best, _, scores = phase_scan(a, b, max_offset)
        per_clip.append(best)
        for delta, score in scores.items():
            overlap = len(a) - abs(delta)
            totals[delta] = totals.get(delta, 0.0) + score * overlap
            weights[delta] = weights.get(delta, 0) + overlap
    curve = {delta: totals[delta] / weights[delta] for delta in totals}
    best = max(curve, key=lambda d: (round(curve[d], 9), -abs(d)))
    return best, curve[best], per_clip


def score_robot(
    model: CrossEmbodimentEncoder,
    corpus: EncoderCorpus,
    robot: str,
    *,
    context_frames: int,
    max_phase_offset: int,
    seed: int,
) -> dict[str, Any]:
    """Alignment, random baseline and phase scan of ``robot`` on the validation clips of ``corpus``."""
    clips = corpus.validation_clips
    predicted = [encode_sequence(model, corpus.features[robot][c], context_frames=context_frames) for c in clips]
    labels = [corpus.labels[c] for c in clips]
    tables = latent_metrics({robot: np.concatenate(predicted)}, np.concatenate(labels), seed=seed)
    offset, cosine, per_clip = phase_scan_clips(predicted, labels, max_phase_offset)
    return {
        "alignment": tables["alignment"][robot],
        "alignment_random": tables["alignment_random"][robot],
        "phase_offset_frames": offset,
        "phase_cosine": cosine,
        "clip_phase_offsets": dict(zip(clips, per_clip, strict=True)),
    }


def _offset_recovery(scores: Mapping[str, Any], corruption: Corruption, seed: int) -> dict[str, Any]:
    """For ``clip_offset``: the offset each validation clip received and how many clips the scan found back."""
    if corruption.kind != "clip_offset":
        return {}
    found = scores["clip_phase_offsets"]
    drawn = {c: clip_offset_frames(seed, c, int(corruption.magnitude)) for c in found}
    return {"clip_offsets_drawn": drawn, "clip_offsets_recovered": sum(found[c] == drawn[c] for c in found)}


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

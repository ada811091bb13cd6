"""Variant comparisons: equal-step data scaling, cross-encoder agreement, held-out-robot columns, morphology."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crossbfm.datasets.canonical import CANONICAL_DIM, JOINT_MASK, KEY_MASK, KEY_POS
from crossbfm.encoder import (
    CrossEmbodimentEncoder,
    EncoderConfig,
    EncoderCorpus,
    TrainConfig,
    encode_sequence,
    evaluate_encoder,
    load_encoder,
    mean_cosine,
    plan_variants,
    run_variant,
)
from crossbfm.encoder.ablations import cross_encoder_tables, held_out_columns, morphology_distance, robot_morphology
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.robots.slots import JOINT_SLOTS

torch.set_num_threads(1)
TINY = EncoderConfig(hidden=32, heads=4)
FAST = TrainConfig(epochs=2, batch_windows=4, learning_rate=3e-3, validate_every_epochs=4, device="cpu")


@pytest.fixture(scope="module")
def corpus():
    return synthetic_corpus(frames=260, train_clips=4, validation_clips=2)


def run(corpus, spec, config, tmp_path):
    return run_variant(
        corpus, spec, config, scratch_dir=tmp_path / spec.name / "s", out_dir=tmp_path / spec.name, fps_hz=30.0
    )


def test_fraction_variant_with_the_default_budget_takes_the_unified_steps(corpus, tmp_path):
    unified, quarter = plan_variants(corpus.robots, TINY, data_fractions=(0.25,))
    assert quarter.fraction_budget == "steps"
    full = run(corpus, unified, FAST, tmp_path)
    scaled = run(corpus, quarter, FAST, tmp_path)
    assert full["optimizer_steps"] == FAST.epochs * -(-full["windows_per_epoch"] // FAST.batch_windows)
    assert scaled["optimizer_steps"] == full["optimizer_steps"]
    assert scaled["windows_per_epoch"] < full["windows_per_epoch"] / 2 and scaled["epochs"] > FAST.epochs
    assert scaled["train_frames"] < 0.3 * full["train_frames"]
    same_epochs = plan_variants(corpus.robots, TINY, unified=False, data_fractions=(0.25,), fraction_budget="epochs")[0]
    cut = run_variant(corpus, same_epochs, FAST, scratch_dir=tmp_path / "e" / "s", out_dir=tmp_path / "e", fps_hz=30.0)
    assert cut["epochs"] == FAST.epochs and cut["optimizer_steps"] < full["optimizer_steps"] / 2


def test_cross_agreement_of_one_model_is_its_agreement_of_fresh_models_the_random_level(corpus):
    torch.manual_seed(0)
    first = CrossEmbodimentEncoder(TINY)
    torch.manual_seed(1)
    second = CrossEmbodimentEncoder(TINY)
    robots = ["robot_a", "robot_b"]
    within = evaluate_encoder(first, corpus, robots, context_frames=64, seed=0)
    same = cross_encoder_tables({r: first for r in robots}, corpus, context_frames=64, seed=0)
    assert same == within
    fresh = cross_encoder_tables({"robot_a": first, "robot_b": second}, corpus, context_frames=64, seed=0)
    # one untrained model agrees with itself across robots clearly above the random level
    assert within["agreement"]["robot_a|robot_b"] - within["agreement_random"]["robot_a|robot_b"] > 0.08
    assert abs(fresh["agreement"]["robot_a|robot_b"] - fresh["agreement_random"]["robot_a|robot_b"]) < 0.1


def test_held_out_column_reads_only_the_held_out_robots_frames(corpus, tmp_path):
    spec = plan_variants(corpus.robots, TINY, unified=False, leave_one_robot_out=True)[0]
    metrics = run(corpus, spec, dataclasses.replace(FAST, epochs=4), tmp_path)
    model = load_encoder(tmp_path / spec.name / "encoder.safetensors")
    morphologies = {r: robot_morphology([corpus.features[r][c] for c in corpus.train_clips]) for r in corpus.robots}
    columns = held_out_columns(metrics, None, morphologies)
    held = "robot_a"
    assert columns["held_out_robot"] == held and columns["retained"] is None
    labels = np.concatenate([corpus.labels[c] for c in corpus.validation_clips])
    own = np.concatenate(
        [encode_sequence(model, corpus.features[held][c], context_frames=64) for c in corpus.validation_clips]
    )
    assert columns["held_out_alignment"] == pytest.approx(mean_cosine(own, labels), rel=1e-6)
    # the seen robots' validation frames replaced by noise: the held-out column does not move
    rng = np.random.default_rng(0)
    noisy = {
        r: {
            c: (x if r == held or c in corpus.train_clips else rng.normal(size=x.shape).astype(np.float32))
            for c, x in clips.items()
        }
        for r, clips in corpus.features.items()
    }
    other = EncoderCorpus(noisy, corpus.labels, corpus.train_clips, corpus.validation_clips)
    tables = evaluate_encoder(model, other, corpus.robots, context_frames=64, seed=0)
    moved = held_out_columns(
        {**metrics, **tables}, {"alignment": {held: 2 * columns["held_out_alignment"]}}, morphologies
    )
    assert moved["held_out_alignment"] == pytest.approx(columns["held_out_alignment"], rel=1e-6)
    assert moved["retained"] == pytest.approx(0.5)
    assert moved["seen_alignment"] < columns["seen_alignment"] - 0.2


def body(slots, scale: float = 1.0, frames: int = 30):
    """Canonical frames of a robot filling ``slots``, its key bodies at fixed offsets times ``scale``."""
    x = np.zeros((frames, CANONICAL_DIM), np.float32)
    x[:, JOINT_MASK] = [s in slots for s in JOINT_SLOTS]
    x[:, KEY_MASK] = 1.0
    # left/right knee, foot, elbow, arm tip relative to the root (heading frame, robot heights)
    offsets = np.array([[0, 0.1, -0.4], [0, 0.1, -0.8], [0, 0.3, 0.2], [0.2, 0.3, 0.1]])
    mirrored = offsets * [1, -1, 1]
    x[:, KEY_POS] = scale * np.concatenate([offsets, mirrored]).reshape(-1)
    return x


def test_morphology_distance_from_slot_coverage_and_segment_ratios():
    legs = [s for s in JOINT_SLOTS if "hip" in s or "knee" in s or "ankle" in s]
    full = robot_morphology([body(JOINT_SLOTS)])
    assert full.slots == frozenset(JOINT_SLOTS) and len(full.segments) == 6
    assert full.segments["left_shank"] == pytest.approx(0.4) and full.segments["right_thigh"] == pytest.approx(
        np.hypot(0.1, 0.4)
    )
    assert morphology_distance(full, full) == {"slots": 0.0, "segments": 0.0, "distance": 0.0}
    longer = robot_morphology([body(JOINT_SLOTS, scale=1.25)])
    assert morphology_distance(full, longer)["segments"] == pytest.approx(np.log(1.25), rel=1e-5)
    legged = robot_morphology([body(legs)])
    d = morphology_distance(full, legged)
    assert d["slots"] == pytest.approx(1 - len(legs) / len(JOINT_SLOTS)) and d["distance"] == pytest.approx(d["slots"])
    metrics = {
        "held_out_robots": ["c"],
        "train_robots": ["a", "b"],
        "alignment": {"a": 0.9, "b": 0.8, "c": 0.4},
        "alignment_random": {"a": 0.0, "b": 0.0, "c": 0.01},
        "agreement": {"a|b": 0.9, "a|c": 0.5, "b|c": 0.3},
    }
    columns = held_out_columns(metrics, {"alignment": {"c": 0.5}}, {"a": legged, "b": longer, "c": full})
    assert columns["nearest_training_robot"] == "b" and columns["held_out_agreement_with_seen"] == pytest.approx(0.4)
    assert columns["retained"] == pytest.approx(0.8) and columns["seen_alignment"] == pytest.approx(0.85)

"""Distillation on a corpus with known structure: it learns, it is reproducible, it resumes exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crossbfm.datasets.mcap_io import McapReader
from crossbfm.encoder import EncoderConfig, TrainConfig, load_encoder, plan_variants, run_variant, train_encoder
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.encoder.train import CHECKPOINT_NAME
from crossbfm.errors import InputError

torch.set_num_threads(1)
TINY = EncoderConfig(hidden=32, heads=4)
FAST = TrainConfig(epochs=24, batch_windows=4, learning_rate=3e-3, validate_every_epochs=8, device="cpu")


@pytest.fixture(scope="module")
def corpus():
    return synthetic_corpus(frames=260)


@pytest.fixture(scope="module")
def unified(corpus, tmp_path_factory):
    """The unified variant trained once, its files and metrics."""
    spec = plan_variants(corpus.robots, TINY)[0]
    out = tmp_path_factory.mktemp("unified")
    metrics = run_variant(corpus, spec, FAST, scratch_dir=out / "scratch", out_dir=out / "out", fps_hz=30.0)
    return out, metrics


def test_encoder_learns_the_shared_latent_far_above_the_random_baseline(unified, corpus):
    _, metrics = unified
    for robot in corpus.robots:
        assert metrics["alignment"][robot] > 0.85
        assert metrics["alignment"][robot] - metrics["alignment_random"][robot] > 0.8
    for pair, agreement in metrics["agreement"].items():
        assert agreement > 0.9 and agreement - metrics["agreement_random"][pair] > 0.8
    assert metrics["train_loss"] < 0.15 and metrics["parameters"] < 100_000


def test_variant_files_checkpoint_cleanup_and_curves(unified, corpus):
    out, metrics = unified
    assert sorted(p.name for p in (out / "out").iterdir()) == ["curves.mcap", "encoder.safetensors", "metrics.json"]
    assert not (out / "scratch" / CHECKPOINT_NAME).exists()
    model = load_encoder(out / "out" / "encoder.safetensors")
    assert model.config == TINY
    with McapReader(out / "out" / "curves.mcap") as curves:
        train = curves.read_arrays("/encoder/train")
        validation = curves.read_arrays("/encoder/validation")
        assert curves.channel_metadata("/encoder/validation")["robots"] == ",".join(corpus.robots)
    np.testing.assert_array_equal(train["epoch"], np.arange(1, 25))
    np.testing.assert_array_equal(validation["epoch"], [8, 16, 24])
    assert train["train_loss"][-1] < 0.3 * train["train_loss"][0]
    final = [metrics["alignment"][r] for r in corpus.robots]
    np.testing.assert_allclose(validation["alignment"][-1], final, rtol=1e-12)


def test_same_seed_gives_byte_identical_files_other_seed_differs(corpus, tmp_path):
    spec = plan_variants(corpus.robots, TINY)[0]
    short = dataclasses.replace(FAST, epochs=2, validate_every_epochs=1)
    for name, config in (("a", short), ("b", short), ("c", dataclasses.replace(short, seed=1))):
        run_variant(corpus, spec, config, scratch_dir=tmp_path / name / "s", out_dir=tmp_path / name, fps_hz=30.0)
    for file in ("encoder.safetensors", "curves.mcap", "metrics.json"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes()
    assert (tmp_path / "a" / "encoder.safetensors").read_bytes() != (
        tmp_path / "c" / "encoder.safetensors"
    ).read_bytes()


class Interrupted(Exception):
    pass


def test_interrupted_training_resumes_to_the_uninterrupted_result(corpus, tmp_path):
    config = dataclasses.replace(FAST, epochs=5, validate_every_epochs=2)
    kwargs = {"train_robots": corpus.robots, "eval_robots": corpus.robots}
    straight = train_encoder(corpus, TINY, config, tmp_path / "straight", **kwargs)

    def stop_after_two(record):
        if record["epoch"] == 2:
            raise Interrupted

    with pytest.raises(Interrupted):
        train_encoder(corpus, TINY, config, tmp_path / "resumed", on_epoch_end=stop_after_two, **kwargs)
    resumed = train_encoder(corpus, TINY, config, tmp_path / "resumed", **kwargs)
    assert resumed.resumed_from_epoch == 2 and straight.resumed_from_epoch == 0
    assert [r["epoch"] for r in resumed.history] == [1, 2, 3, 4, 5]
    for a, b in zip(straight.history, resumed.history, strict=True):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-6)
    for key, value in straight.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, atol=1e-6, rtol=1e-5)


def test_checkpoint_of_another_configuration_is_refused(corpus, tmp_path):
    config = dataclasses.replace(FAST, epochs=1)
    kwargs = {"train_robots": corpus.robots, "eval_robots": corpus.robots}
    train_encoder(corpus, TINY, config, tmp_path, **kwargs)
    with pytest.raises(InputError, match="train_config"):
        train_encoder(corpus, TINY, dataclasses.replace(config, learning_rate=1e-3), tmp_path, **kwargs)
    extended = train_encoder(corpus, TINY, dataclasses.replace(config, epochs=2), tmp_path, **kwargs)
    assert extended.resumed_from_epoch == 1 and len(extended.history) == 2
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable safetensors"):
        train_encoder(corpus, TINY, config, tmp_path, **kwargs)


def test_leave_one_robot_out_scores_the_held_out_robot(corpus, tmp_path):
    spec = next(s for s in plan_variants(corpus.robots, TINY, unified=False, leave_one_robot_out=True))
    assert spec.name == "loro__robot_a"
    config = dataclasses.replace(FAST, epochs=12)
    metrics = run_variant(corpus, spec, config, scratch_dir=tmp_path / "s", out_dir=tmp_path / "o", fps_hz=30.0)
    assert metrics["held_out_robots"] == ["robot_a"] and set(metrics["alignment"]) == set(corpus.robots)
    # robot_a observes the motion through its own map on its own columns: unseen, it is not solved
    trained = np.mean([metrics["alignment"][r] for r in ("robot_b", "robot_c")])
    assert trained > 0.6 and metrics["held_out_alignment_mean"] < trained - 0.3


@pytest.mark.slow
def test_stage_defaults_learn_at_paper_size(tmp_path):
    """H = 256, lr 2e-4, 22 windows x 3 robots, the stage's 20 epochs: about 80 steps here."""
    from crossbfm.stages.encoder import EncoderParams, encoder_configs

    model_config, config = encoder_configs(EncoderParams(device="cpu"))
    assert model_config == EncoderConfig() and config.epochs == 20
    corpus = synthetic_corpus(train_clips=8, validation_clips=2, frames=640, seed=5)
    spec = plan_variants(corpus.robots, model_config)[0]
    metrics = run_variant(corpus, spec, config, scratch_dir=tmp_path / "s", out_dir=tmp_path / "o", fps_hz=30.0)
    assert metrics["parameters"] == 3_267_328
    assert metrics["alignment_mean"] > 0.9 and metrics["agreement_mean"] > 0.9
    assert metrics["alignment_random_mean"] < 0.1

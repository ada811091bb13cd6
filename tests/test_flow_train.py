"""Training of the latent generator: exact resume after an interruption, chunk drawing, a tiny model
that overfits one chunk and samples it back, autoregressive chunks that join without a jump."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.errors import InputError
from crossbfm.flow.dataset import ChunkSampler, FlowCorpus
from crossbfm.flow.evaluate import unit_rows
from crossbfm.flow.model import FlowConfig, VelocityField
from crossbfm.flow.sampling import StreamRequest, generate_streams
from crossbfm.flow.train import MIN_REMAINING_TIME, FlowTrainConfig, flow_matching_loss, seeded_generator, train_flow

torch.set_num_threads(1)


def smooth_corpus() -> FlowCorpus:
    """The encoder's synthetic corpus (smooth latent trajectories) under walk / run clip names."""
    c = synthetic_corpus(("g1",), train_clips=4, validation_clips=1, frames=120)
    names = {old: f"{('walk', 'run')[i % 2]}{i + 1}_subject1" for i, old in enumerate(c.labels)}
    return FlowCorpus(
        {names[k]: v for k, v in c.labels.items()},
        {names[k]: v for k, v in c.features["g1"].items()},
        tuple(names[k] for k in c.train_clips),
        tuple(names[k] for k in c.validation_clips),
    )


TINY = FlowConfig(modes=("run", "walk"), width=32, layers=1, heads=4, chunk_frames=16, history_frames=4, time_dim=16)


def test_resumed_training_repeats_the_uninterrupted_run(tmp_path):
    corpus = smooth_corpus()
    config = FlowTrainConfig(epochs=2, steps_per_epoch=2, batch_chunks=4, held_out_chunks=4, device="cpu")
    whole = train_flow(corpus, TINY, config, tmp_path / "whole")
    first = FlowTrainConfig(**{**config.__dict__, "epochs": 1})
    train_flow(corpus, TINY, first, tmp_path / "split")
    resumed = train_flow(corpus, TINY, config, tmp_path / "split")
    assert resumed.resumed_from_epoch == 1 and resumed.history == whole.history
    for name, tensor in whole.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[name], tensor, rtol=0, atol=0)
    assert "held_out_loss" in whole.history[-1]
    other = FlowTrainConfig(**{**config.__dict__, "learning_rate": 1e-3})
    with pytest.raises(InputError, match="remove the checkpoint"):
        train_flow(corpus, TINY, other, tmp_path / "split")


def test_chunks_are_drawn_whole_with_masked_history():
    corpus = smooth_corpus()
    sampler = ChunkSampler(corpus, corpus.train_clips, TINY.modes, chunk_frames=16, history_frames=4)
    clip = corpus.train_clips[0]
    batch = sampler.batch([(clip, 0), (clip, 2), (clip, 10)])
    np.testing.assert_array_equal(batch.target[2].numpy(), corpus.latents[clip][10:26])
    np.testing.assert_array_equal(batch.condition.history[2].numpy(), corpus.latents[clip][6:10])
    assert batch.condition.history_valid.tolist() == [[False] * 4, [False, False, True, True], [True] * 4]
    assert batch.condition.mode.tolist() == [TINY.modes.index("walk")] * 3
    short = FlowCorpus(
        {"walk1_subject1": corpus.latents[clip][:10]},
        {"walk1_subject1": corpus.motion[clip][:10]},
        ("walk1_subject1",),
        (),
    )
    with pytest.raises(InputError, match="16 frames of one chunk"):
        ChunkSampler(short, short.train_clips, TINY.modes, chunk_frames=16, history_frames=4)


def adjacent_cosines(streams: np.ndarray) -> np.ndarray:
    """Cosine between consecutive frames ``(S, T - 1)`` of streams ``(S, T, d)``."""
    unit = unit_rows(streams)
    return np.einsum("std,std->st", unit[:, 1:], unit[:, :-1])


def test_tiny_model_overfits_one_chunk_and_samples_it_back(tmp_path):
    corpus = smooth_corpus()
    clip = corpus.train_clips[0]
    one = FlowCorpus({clip: corpus.latents[clip][:16]}, {clip: corpus.motion[clip][:16]}, (clip,), ())
    config = FlowTrainConfig(epochs=3, steps_per_epoch=100, batch_chunks=16, learning_rate=3e-3, device="cpu")
    result = train_flow(one, TINY, config, tmp_path)
    # a zero velocity scores E|z_1 - eps|^2 / d = 2 per dimension: the loss goes to ~1 % of that
    assert result.history[-1]["train_loss"] < 0.02
    # the velocity the sampler uses, at its 20 times (t = 0 and 0.95 included), against z_1 - eps
    sampler = ChunkSampler(one, one.train_clips, TINY.modes, chunk_frames=16, history_frames=4)
    batch = sampler.batch([(clip, 0)] * 20)
    noise = torch.randn(batch.target.shape, generator=torch.Generator().manual_seed(7))
    t = torch.arange(20) / 20
    z_t = (1 - t[:, None, None]) * noise + t[:, None, None] * batch.target
    with torch.no_grad():
        error = result.model(z_t, t, batch.condition) - (batch.target - noise)
    assert error.square().mean() < 0.03
    streams = generate_streams(result.model, [StreamRequest(mode="walk")] * 4, 16, seed=1)
    cosine = np.einsum("std,td->st", unit_rows(streams), unit_rows(one.latents[clip]))
    assert cosine.mean() > 0.95, cosine.mean(axis=1)


def test_autoregressive_chunks_join_without_a_jump(tmp_path):
    """Chunks after the first continue the last generated frames: the seam is as smooth as a chunk's inside."""
    slow = synthetic_corpus(("g1",), train_clips=4, validation_clips=0, frames=120, fps_hz=240.0)
    names = {old: f"walk{i + 1}_subject1" for i, old in enumerate(slow.labels)}
    # motion features all zero: they say nothing, so continuity can only come from the history
    corpus = FlowCorpus(
        {names[k]: v for k, v in slow.labels.items()},
        {names[k]: np.zeros_like(v) for k, v in slow.features["g1"].items()},
        tuple(names[k] for k in slow.train_clips),
        (),
    )
    model_config = FlowConfig(**{**TINY.__dict__, "modes": ("walk",)})
    config = FlowTrainConfig(epochs=3, steps_per_epoch=100, batch_chunks=16, learning_rate=3e-3, device="cpu")
    model = train_flow(corpus, model_config, config, tmp_path).model
    request = StreamRequest(mode="walk")
    cosines = adjacent_cosines(generate_streams(model, [request] * 4, 64, seed=1))  # 4 chunks of 16 frames
    seams = cosines[:, [15, 31, 47]]
    within = np.delete(cosines, [15, 31, 47], axis=1)
    # the same chunks sampled apart (no history) and put end to end: the jump a seam would be
    apart = np.concatenate([generate_streams(model, [request] * 4, 16, seed=s) for s in range(4)], axis=1)
    jumps = adjacent_cosines(apart)[:, [15, 31, 47]]
    assert within.mean() > 0.9
    assert seams.mean() > within.mean() - 0.1, (seams.mean(), within.mean())
    assert seams.mean() > jumps.mean() + 0.2, (seams.mean(), jumps.mean())


def test_loss_is_the_clean_chunk_error_over_the_remaining_time():
    """The velocity error against z_1 - eps equals |z_1_hat - z_1| / max(1 - t, 0.05) on the interpolant."""
    corpus = smooth_corpus()
    torch.manual_seed(0)
    model = VelocityField(TINY).eval()
    sampler = ChunkSampler(corpus, corpus.train_clips, TINY.modes, chunk_frames=16, history_frames=4)
    batch = sampler.batch(sampler.draw(np.random.default_rng(0), 8))
    with torch.no_grad():
        loss = flow_matching_loss(model, batch, seeded_generator(0, 3), 0.0)
        draws = seeded_generator(0, 3)  # the same draws, in the loss's order: noise, then times
        noise = torch.randn(batch.target.shape, generator=draws)
        t = torch.sigmoid(torch.randn(8, generator=draws))[:, None, None]
        z_t = (1 - t) * noise + t * batch.target
        clean_error = model.denoise(z_t, t.flatten(), batch.condition) - batch.target
        expected = (clean_error / (1 - t).clamp_min(MIN_REMAINING_TIME)).square().mean()
    torch.testing.assert_close(loss, expected, rtol=1e-4, atol=0)

"""Training of the latent generator: exact resume after an interruption, chunk drawing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.errors import InputError
from crossbfm.flow.dataset import ChunkSampler, FlowCorpus
from crossbfm.flow.model import FlowConfig
from crossbfm.flow.train import FlowTrainConfig, train_flow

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

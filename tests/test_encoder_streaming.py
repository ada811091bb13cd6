"""Frame-by-frame inference equals whole-clip inference on the same history (paper-size model)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crossbfm.encoder import CrossEmbodimentEncoder, EncoderConfig, StreamingEncoder, encode_sequence

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model() -> CrossEmbodimentEncoder:
    torch.manual_seed(0)
    return CrossEmbodimentEncoder(EncoderConfig()).eval()  # H = 256, the deployed size


def test_streaming_equals_batch_across_context_resets_for_several_streams(model):
    rng = np.random.default_rng(0)
    clips = rng.normal(size=(2, 150, 163)).astype(np.float32)  # 150 frames = 2 resets at context 64
    batch = np.stack([encode_sequence(model, clip, context_frames=64) for clip in clips])
    stream = StreamingEncoder(model, context_frames=64, streams=2)
    online = np.stack([stream.step(clips[:, t]) for t in range(150)], axis=1)
    np.testing.assert_allclose(online, batch, atol=2e-4, rtol=0)
    assert stream.frames_seen == 150
    # the first chunk is the plain forward pass over the history so far
    with torch.no_grad():
        direct = model(torch.from_numpy(clips[:, :64])).numpy()
    np.testing.assert_allclose(batch[:, :64], direct, atol=2e-4, rtol=0)
    # a reset starts a new clip: the same frames give the same latents again
    stream.reset()
    again = np.stack([stream.step(clips[:, t]) for t in range(5)], axis=1)
    np.testing.assert_allclose(again, online[:, :5], atol=1e-6, rtol=0)


def test_batch_encoding_does_not_depend_on_how_chunks_are_grouped(model):
    clip = np.random.default_rng(1).normal(size=(200, 163)).astype(np.float32)
    a = encode_sequence(model, clip, context_frames=64, chunk_batch=1)
    b = encode_sequence(model, clip, context_frames=64, chunk_batch=8)
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
    assert a.shape == (200, 256) and np.allclose(np.linalg.norm(a, axis=1), 16.0, atol=1e-4)


def test_bidirectional_encoder_cannot_stream():
    with pytest.raises(ValueError, match="bidirectional"):
        StreamingEncoder(CrossEmbodimentEncoder(EncoderConfig(hidden=16, heads=2, causal=False)), context_frames=8)

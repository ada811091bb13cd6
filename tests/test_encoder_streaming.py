"""Frame-by-frame inference equals whole-clip inference on the same history (paper-size model)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crossbfm.encoder import CrossEmbodimentEncoder, EncoderConfig, StreamingEncoder, encode_sequence

torch.set_num_threads(1)


def paper_size(positions: str) -> CrossEmbodimentEncoder:
    torch.manual_seed(0)
    return CrossEmbodimentEncoder(EncoderConfig(positions=positions)).eval()  # H = 256, the deployed size


@pytest.fixture(scope="module")
def rotary() -> CrossEmbodimentEncoder:
    return paper_size("rotary")


@pytest.fixture(scope="module")
def absolute() -> CrossEmbodimentEncoder:
    return paper_size("absolute")


def test_sliding_stream_equals_batch_for_several_streams_with_no_reset(rotary):
    rng = np.random.default_rng(0)
    clips = rng.normal(size=(2, 300, 163)).astype(np.float32)  # past one output block (128) of batch inference
    batch = np.stack([encode_sequence(rotary, clip, context_frames=16) for clip in clips])
    stream = StreamingEncoder(rotary, context_frames=16, streams=2)
    online = np.stack([stream.step(clips[:, t]) for t in range(300)], axis=1)
    np.testing.assert_allclose(online, batch, atol=2e-4, rtol=0)
    assert stream.frames_seen == 300
    # the whole clip in one pass with a 16-frame attention window: the same latents
    with torch.no_grad():
        direct = rotary(torch.from_numpy(clips[:, :200]), attention_window=16).numpy()
    np.testing.assert_allclose(batch[:, :200], direct, atol=2e-4, rtol=0)
    # no reset: frame 16 (a chunk start of the restarting policy) still sees frames 1..15
    changed = clips[0].copy()
    changed[10] += 3.0
    moved = encode_sequence(rotary, changed, context_frames=16)
    assert np.abs(moved[16] - batch[0, 16]).max() > 1e-3
    # the receptive field is layers * (context - 1) = 60 frames: frame 71 no longer depends on frame 10
    np.testing.assert_allclose(moved[71:], batch[0, 71:], atol=1e-5, rtol=0)
    assert np.abs(moved[70] - batch[0, 70]).max() > 1e-6
    stream.reset()
    again = np.stack([stream.step(clips[:, t]) for t in range(5)], axis=1)
    np.testing.assert_allclose(again, online[:, :5], atol=1e-6, rtol=0)


def test_restarting_stream_equals_batch_across_context_resets(absolute):
    rng = np.random.default_rng(0)
    clips = rng.normal(size=(2, 150, 163)).astype(np.float32)  # 150 frames = 2 resets at context 64
    batch = np.stack([encode_sequence(absolute, clip, context_frames=64) for clip in clips])
    stream = StreamingEncoder(absolute, context_frames=64, streams=2)
    online = np.stack([stream.step(clips[:, t]) for t in range(150)], axis=1)
    np.testing.assert_allclose(online, batch, atol=2e-4, rtol=0)
    with torch.no_grad():  # the first chunk is the plain forward pass over the history so far
        direct = absolute(torch.from_numpy(clips[:, :64])).numpy()
    np.testing.assert_allclose(batch[:, :64], direct, atol=2e-4, rtol=0)
    # a chunk start sees no history: frame 64 equals frame 0 given the same input
    restarted = encode_sequence(absolute, np.concatenate([clips[0, :64], clips[0, :64]]), context_frames=64)
    np.testing.assert_allclose(restarted[64:], restarted[:64], atol=1e-5, rtol=0)


@pytest.mark.parametrize("positions", ["rotary", "absolute"])
def test_batch_encoding_does_not_depend_on_how_chunks_are_grouped(positions, rotary, absolute):
    model = rotary if positions == "rotary" else absolute
    clip = np.random.default_rng(1).normal(size=(300, 163)).astype(np.float32)  # 2 blocks at context 16
    a = encode_sequence(model, clip, context_frames=16, chunk_batch=1)
    b = encode_sequence(model, clip, context_frames=16, chunk_batch=64)
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
    assert a.shape == (300, 256) and np.allclose(np.linalg.norm(a, axis=1), 16.0, atol=1e-4)


def test_bidirectional_encoder_cannot_stream():
    with pytest.raises(ValueError, match="bidirectional"):
        StreamingEncoder(CrossEmbodimentEncoder(EncoderConfig(hidden=16, heads=2, causal=False)), context_frames=8)


RING_FRAMES = 100
"""Frames streamed at the deployed context of 64: past the ring (36 slides, or one restart)."""
FAST_COSINE = {"fp32": 0.99999, "int8": 0.999}
"""Lowest per-frame cosine of the fast kernel's latents to the torch kernel's, by weight precision."""


@pytest.fixture(scope="module")
def torch_streams(rotary, absolute) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Two streams of random frames and the torch kernel's latents of them, by positions."""
    clips = np.random.default_rng(2).normal(size=(2, RING_FRAMES, 163)).astype(np.float32)
    latents = {}
    for positions, model in (("rotary", rotary), ("absolute", absolute)):
        reference = StreamingEncoder(model, context_frames=64, streams=2)
        latents[positions] = np.stack([reference.step(clips[:, t]) for t in range(RING_FRAMES)], axis=1)
    return clips, latents


@pytest.mark.parametrize("weights", ["fp32", "int8"])
@pytest.mark.parametrize("positions", ["rotary", "absolute"])
def test_fast_stream_follows_the_torch_stream_past_the_ring_and_repeats_byte_for_byte(
    positions, weights, rotary, absolute, torch_streams
):
    model = rotary if positions == "rotary" else absolute
    clips, latents = torch_streams
    expected = latents[positions]
    fast = StreamingEncoder(model, context_frames=64, streams=2, fast=True, weights=weights)
    online = np.stack([fast.step(clips[:, t]) for t in range(RING_FRAMES)], axis=1)
    assert online.dtype == np.float32 and online.shape == (2, RING_FRAMES, 256)
    cosine = (online * expected).sum(-1) / (np.linalg.norm(online, axis=-1) * np.linalg.norm(expected, axis=-1))
    assert cosine.min() >= FAST_COSINE[weights], (positions, weights, cosine.min(), cosine.argmin())
    if weights == "fp32":
        np.testing.assert_allclose(online, expected, atol=1e-4, rtol=0)
        batch = encode_sequence(model, clips[1], context_frames=64)
        np.testing.assert_allclose(online[1], batch, atol=2e-4, rtol=0)
    else:  # the weights really are int8: off the fp32 latents by more than float32 rounding
        assert np.abs(online - expected).max() > 1e-3
    again = StreamingEncoder(model, context_frames=64, streams=2, fast=True, weights=weights)
    repeated = np.stack([again.step(torch.from_numpy(clips[:, t])) for t in range(RING_FRAMES)], axis=1)
    assert repeated.tobytes() == online.tobytes()
    fast.reset()  # a new clip: the first frames come out as from a fresh stream
    restarted = np.stack([fast.step(clips[:, t]) for t in range(3)], axis=1)
    assert restarted.tobytes() == online[:, :3].tobytes()


def test_fast_stream_needs_an_fp32_cpu_model_and_a_known_precision():
    model = CrossEmbodimentEncoder(EncoderConfig(hidden=16, heads=2))
    with pytest.raises(ValueError, match=r"fast=True needs an fp32 model on the CPU \(this one is torch.float64"):
        StreamingEncoder(model.double(), context_frames=8, fast=True)
    with pytest.raises(ValueError, match=r"weights='fp16' not in \('int8', 'fp32'\)"):
        StreamingEncoder(model.float(), context_frames=8, fast=True, weights="fp16")
    with pytest.raises(ValueError, match="it needs fast=True"):
        StreamingEncoder(model, context_frames=8, weights="fp32")

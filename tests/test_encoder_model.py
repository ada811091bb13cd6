"""The encoder network: parameter count, sphere output, causality, padding, configuration errors."""

from __future__ import annotations

import pytest
import torch

from crossbfm.encoder import CrossEmbodimentEncoder, EncoderConfig, parameter_count
from crossbfm.errors import ConfigError

torch.set_num_threads(1)


def tiny(causal: bool = True) -> CrossEmbodimentEncoder:
    torch.manual_seed(0)
    return CrossEmbodimentEncoder(EncoderConfig(hidden=32, heads=4, causal=causal)).eval()


def test_paper_size_has_3_27m_parameters_and_no_stored_positional_table():
    # input 163*256+256, 4 layers x (qkv 3*256*257 + out 256*257 + ff 256*1025 + 1024*257 + 2 LN),
    # final LN 512, head 256*257; rotary and absolute positions add no parameters
    for positions in ("rotary", "absolute"):
        model = CrossEmbodimentEncoder(EncoderConfig(positions=positions))
        assert parameter_count(model) == 3_267_328
        assert not any("positional" in key for key in model.state_dict())
        layer = model.layers[0]
        assert layer.heads == 8 and layer.ff1.out_features == 1024
    assert model.positional_encoding.shape == (1024, 256)


def test_rotary_latents_do_not_depend_on_where_the_window_starts():
    """Rotary scores see only frame offsets: the same frames give the same latents at any start,
    while an absolute encoder's latents change with the frame's index in the window."""
    x = torch.randn(1, 40, 163)
    shifted = torch.cat([torch.randn(1, 15, 163), x], dim=1)  # the same 40 frames, starting at index 15
    for positions, same in (("rotary", True), ("absolute", False)):
        torch.manual_seed(0)
        model = CrossEmbodimentEncoder(EncoderConfig(hidden=32, heads=4, positions=positions)).eval()
        with torch.no_grad():
            plain = model(x, attention_window=10)
            later = model(shifted, attention_window=10)[:, 15:]
        # frames 4 * (10 - 1) = 36 on have their whole receptive field inside both sequences
        gap = (plain[:, 36:] - later[:, 36:]).abs().max()
        assert (gap < 1e-4) if same else (gap > 1e-2), (positions, float(gap))


def test_outputs_lie_on_the_sphere_of_radius_16():
    z = tiny()(torch.randn(3, 40, 163))
    assert z.shape == (3, 40, 256)
    torch.testing.assert_close(z.norm(dim=-1), torch.full((3, 40), 16.0))


def test_causal_frames_ignore_the_future_bidirectional_do_not():
    x = torch.randn(1, 30, 163)
    changed = x.clone()
    changed[:, 20:] += 5.0
    causal, bidirectional = tiny(True), tiny(False)
    with torch.no_grad():
        torch.testing.assert_close(causal(x)[:, :20], causal(changed)[:, :20])
        assert (causal(x)[:, 20:] - causal(changed)[:, 20:]).abs().max() > 1e-3
        assert (bidirectional(x)[:, :20] - bidirectional(changed)[:, :20]).abs().max() > 1e-3


def test_padding_never_changes_valid_frames():
    x = torch.randn(1, 30, 163)
    padded = torch.cat([x, torch.randn(1, 10, 163) * 9], dim=1)
    valid = torch.arange(40)[None] < 30
    for model in (tiny(True), tiny(False)):
        with torch.no_grad():
            torch.testing.assert_close(model(padded, valid)[:, :30], model(x), atol=1e-5, rtol=1e-5)


def test_bad_configuration_and_overlong_input_are_refused():
    with pytest.raises(ConfigError, match="multiple of heads"):
        EncoderConfig(hidden=30, heads=8)
    with pytest.raises(ConfigError, match="positions='learned'"):
        EncoderConfig(positions="learned")  # type: ignore[arg-type]
    model = CrossEmbodimentEncoder(EncoderConfig(hidden=16, heads=2, max_len=8, positions="absolute"))
    with pytest.raises(ValueError, match="max_len=8"):
        model(torch.zeros(1, 9, 163))
    with pytest.raises(ValueError, match="attention_window needs a causal"):
        tiny(causal=False)(torch.zeros(1, 4, 163), attention_window=2)

"""The velocity field and its sampler: sphere projection, condition dropping, the motion gate, guidance."""

from __future__ import annotations

import math

import pytest
import torch

from crossbfm.errors import ConfigError
from crossbfm.flow.model import FlowCondition, FlowConfig, VelocityField, project_latents
from crossbfm.flow.sampling import guided_velocity, sample_chunk

torch.set_num_threads(1)
CONFIG = FlowConfig(modes=("run", "walk"), width=32, layers=2, heads=4, chunk_frames=16, history_frames=4, time_dim=16)


def model_and_condition(batch: int = 3) -> tuple[VelocityField, FlowCondition]:
    torch.manual_seed(0)
    model = VelocityField(CONFIG).eval()
    with torch.no_grad():  # a trained-looking gate, so motion matters unless dropped
        model.motion_gate.fill_(0.7)
    condition = FlowCondition(
        mode=torch.tensor([0, 1, 0][:batch]),
        history=torch.randn(batch, 4, 256),
        history_valid=torch.tensor([[True] * 4, [False, True, True, True], [True] * 4][:batch]),
        motion=torch.randn(batch, 16, 163),
        motion_valid=torch.ones(batch, 16, dtype=torch.bool),
    )
    return model, condition


def noise(batch: int = 3) -> torch.Tensor:
    return torch.randn(batch, 16, 256, generator=torch.Generator().manual_seed(1))


def test_projection_keeps_every_step_on_the_sphere():
    model, condition = model_and_condition()
    path = sample_chunk(model, 3.0 * noise(), condition, steps=7, guidance=2.5, return_path=True)
    assert path.shape == (7, 3, 16, 256)
    torch.testing.assert_close(path.norm(dim=-1), torch.full((7, 3, 16), 16.0))
    assert not torch.allclose(path[0], path[-1])  # the sampler moves


def test_all_conditions_dropped_at_guidance_one_is_the_unconditional_model():
    model, _ = model_and_condition()
    sampled = sample_chunk(model, noise(), FlowCondition(), steps=5, guidance=1.0)
    z = project_latents(noise(), 16.0)
    with torch.no_grad():
        for k in range(5):
            null = FlowCondition(mode=torch.full((3,), CONFIG.null_mode))
            z_t = z * math.sqrt((1 - k / 5) ** 2 + (k / 5) ** 2)  # read at the interpolant's radius
            z = project_latents(z_t + model(z_t, torch.full((3,), k / 5), null) / 5, 16.0)
    torch.testing.assert_close(sampled, z)


def test_dropping_a_condition_is_the_null_token():
    model, condition = model_and_condition()
    z, t = noise(), torch.tensor([0.2, 0.5, 0.9])
    keep, drop = torch.ones(3, dtype=torch.bool), torch.zeros(3, dtype=torch.bool)
    with torch.no_grad():
        full = model(z, t, condition)
        # mode: left out == the NULL row == training dropout of the mode
        no_mode = model(
            z,
            t,
            FlowCondition(history=condition.history, history_valid=condition.history_valid, motion=condition.motion),
        )
        null_mode = model(
            z,
            t,
            FlowCondition(**{**condition.__dict__, "mode": torch.full((3,), CONFIG.null_mode), "motion_valid": None}),
        )
        dropped_mode = model(z, t, condition.dropped(drop, keep, keep, CONFIG.null_mode))
        torch.testing.assert_close(no_mode, null_mode)
        torch.testing.assert_close(dropped_mode, null_mode)
        # history: left out == every history frame masked == dropped
        no_history = model(
            z, t, FlowCondition(mode=condition.mode, motion=condition.motion, motion_valid=condition.motion_valid)
        )
        torch.testing.assert_close(model(z, t, condition.dropped(keep, drop, keep, CONFIG.null_mode)), no_history)
        # motion: left out == dropped
        no_motion = model(
            z, t, FlowCondition(mode=condition.mode, history=condition.history, history_valid=condition.history_valid)
        )
        torch.testing.assert_close(model(z, t, condition.dropped(keep, keep, drop, CONFIG.null_mode)), no_motion)
        # every condition changes the output when given
        for other in (no_mode, no_history, no_motion):
            assert (full - other).abs().max() > 1e-3
        # all dropped == the unconditional form the sampler uses for guidance
        torch.testing.assert_close(model(z, t, condition.unconditional(CONFIG.null_mode)), model(z, t, FlowCondition()))


def test_motion_gate_starts_at_zero_so_motion_has_no_effect_at_init():
    torch.manual_seed(0)
    model = VelocityField(CONFIG)
    assert model.motion_gate.item() == 0.0
    z, t = noise(2), torch.tensor([0.3, 0.7])
    a = FlowCondition(motion=torch.randn(2, 16, 163), motion_valid=torch.ones(2, 16, dtype=torch.bool))
    b = FlowCondition(motion=100.0 * torch.randn(2, 16, 163), motion_valid=torch.ones(2, 16, dtype=torch.bool))
    out = model(z, t, a)
    torch.testing.assert_close(out, model(z, t, b), rtol=0, atol=0)
    torch.testing.assert_close(out, model(z, t, FlowCondition()), rtol=0, atol=0)
    out.square().mean().backward()
    assert model.motion_gate.grad.abs() > 0  # yet the gate learns


def test_guidance_batched_equals_two_passes():
    model, condition = model_and_condition()
    z, t = noise(), torch.full((3,), 0.4)
    with torch.no_grad():
        batched = guided_velocity(model, z, t, condition, 2.5, batched=True)
        two = guided_velocity(model, z, t, condition, 2.5, batched=False)
        conditional, free = model(z, t, condition), model(z, t, FlowCondition())
    torch.testing.assert_close(batched, two, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(two, free + 2.5 * (conditional - free), atol=1e-5, rtol=1e-5)


def test_frames_attend_by_relative_position():
    """RoPE self-attention: the model is not permutation-equivariant over frames."""
    model, condition = model_and_condition(1)
    z, t = noise(1), torch.tensor([0.5])
    bare = FlowCondition(mode=condition.mode)
    with torch.no_grad():
        out = model(z, t, bare)
        flipped = model(z.flip(1), t, bare).flip(1)
    assert (out - flipped).abs().max() > 1e-3


def test_bad_shapes_are_refused():
    with pytest.raises(ConfigError, match="multiple of heads"):
        FlowConfig(modes=(), width=30, heads=4)
    with pytest.raises(ConfigError, match="not one the flow model was trained on.*run"):
        CONFIG.mode_index("jump")
    model, _ = model_and_condition()
    with pytest.raises(ValueError, match="at most 16 frames"):
        model(torch.zeros(1, 17, 256), torch.zeros(1), FlowCondition())


def test_guidance_with_conditions_given_without_masks():
    """History and motion given without frame masks count as all valid, and guidance still drops them."""
    model, condition = model_and_condition()
    bare = FlowCondition(mode=condition.mode, history=condition.history, motion=condition.motion)
    masked = FlowCondition(
        mode=condition.mode,
        history=condition.history,
        history_valid=torch.ones(3, 4, dtype=torch.bool),
        motion=condition.motion,
        motion_valid=torch.ones(3, 16, dtype=torch.bool),
    )
    z, t = noise(), torch.full((3,), 0.6)
    with torch.no_grad():
        torch.testing.assert_close(
            guided_velocity(model, z, t, bare, 2.5, True),
            guided_velocity(model, z, t, masked, 2.5, False),
            atol=1e-5,
            rtol=1e-5,
        )
        torch.testing.assert_close(model(z, t, bare.unconditional(CONFIG.null_mode)), model(z, t, FlowCondition()))


def test_flow_file_round_trip_and_a_foreign_file_is_refused(tmp_path):
    from crossbfm.encoder.checkpoint import save_encoder
    from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig
    from crossbfm.errors import InputError
    from crossbfm.flow.checkpoint import load_flow, save_flow

    model, condition = model_and_condition()
    save_flow(model, tmp_path / "flow.safetensors")
    loaded = load_flow(tmp_path / "flow.safetensors")
    assert loaded.config == CONFIG and not loaded.training
    z, t = noise(), torch.full((3,), 0.5)
    with torch.no_grad():
        torch.testing.assert_close(loaded(z, t, condition), model(z, t, condition), rtol=0, atol=0)
    save_encoder(CrossEmbodimentEncoder(EncoderConfig(hidden=16, layers=1, heads=2)), tmp_path / "encoder.safetensors")
    with pytest.raises(InputError, match="encoder.safetensors: not a VelocityField file"):
        load_flow(tmp_path / "encoder.safetensors")

"""fb-offline training, BFM-Zero checkpoint loading and prompting helpers."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from crossbfm.bfm.checkpoint import load_backward_model, save_backward_model
from crossbfm.bfm.fb_offline import FBTrainingConfig, TransitionCorpus, future_ranking_auc, train_fb
from crossbfm.bfm.g1_model import load_g1_model
from crossbfm.bfm.g1_obs import OBS_BLOCKS, VELOCITY_BLOCKS, G1ObservationBuilder
from crossbfm.bfm.prompting import goal_latent, reward_latent, tracking_latents
from crossbfm.bfm.sources import load_source
from crossbfm.errors import ConfigError, InputError
from crossbfm.retarget.compare import read_reference_csv
from crossbfm.retarget.retargeter import finite_difference_qvel
from crossbfm.rotations import quat_from_axis_angle

torch.set_num_threads(1)

REFERENCE_CLIPS = ("walk1_subject1", "dance1_subject1", "fallAndGetUp1_subject1")
TINY = FBTrainingConfig(steps=300, batch_size=256)


@pytest.fixture(scope="module")
def builder() -> G1ObservationBuilder:
    return G1ObservationBuilder()


def synthetic_g1_motion(kind: str, seconds: float, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Simple G1 behaviours for tests that must not need ../shared: "march" forward or "wave" in place."""
    t = np.arange(int(seconds * fps)) / fps
    qpos = np.zeros((len(t), 36))
    qpos[:, 2] = 0.78
    qpos[:, 3:7] = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.1 * np.sin(0.5 * t))
    qpos[:, 7:] = np.array([-0.1, 0, 0, 0.3, -0.2, 0] * 2 + [0.0] * 17)
    if kind == "march":
        qpos[:, 0] = 0.6 * t
        phase = 2 * np.pi * 1.2 * t
        qpos[:, 7] += 0.5 * np.sin(phase)
        qpos[:, 10] += 0.6 * np.clip(np.sin(phase), 0, None)
        qpos[:, 13] += 0.5 * np.sin(phase + np.pi)
        qpos[:, 16] += 0.6 * np.clip(np.sin(phase + np.pi), 0, None)
    elif kind == "wave":
        qpos[:, 29] = -1.2 + 0.2 * np.sin(2 * np.pi * 0.8 * t)
        qpos[:, 30] = -0.4 - 0.4 * np.sin(2 * np.pi * 1.5 * t)
        qpos[:, 32] = 1.0 + 0.3 * np.sin(2 * np.pi * 1.5 * t)
    else:
        raise ValueError(kind)
    return qpos, finite_difference_qvel(load_g1_model(), qpos, 1 / fps), fps


@pytest.fixture(scope="module")
def reference_corpus(shared: Path, builder) -> TransitionCorpus:
    folder = shared / "data" / "g1_reference"
    motions = []
    for clip in REFERENCE_CLIPS:  # another retargeter's LAFAN1 -> G1 output, 30 fps poses
        qpos = read_reference_csv(folder / f"{clip}.csv", builder.model.nq)
        motions.append((clip, qpos, finite_difference_qvel(builder.model, qpos, 1 / 30.0), 30.0))
    return TransitionCorpus.from_motions(builder, motions)


@pytest.fixture(scope="module")
def trained(reference_corpus):
    return train_fb(reference_corpus, TINY)


@pytest.fixture(scope="module")
def untrained(reference_corpus):
    return train_fb(reference_corpus, FBTrainingConfig(steps=0))


def test_corpus_transitions_stay_inside_clips(reference_corpus):
    rows = reference_corpus.transition_rows()
    assert len(rows) == len(reference_corpus.obs) - len(REFERENCE_CLIPS)
    assert not np.isin(reference_corpus.clip_starts[1:] - 1, rows).any()


def test_fb_ranks_true_future_states_above_random_ones(reference_corpus, trained, untrained):
    auc = future_ranking_auc(trained[0], reference_corpus, horizon_steps=25, num_pairs=4000, seed=1)
    chance = future_ranking_auc(untrained[0], reference_corpus, horizon_steps=25, num_pairs=4000, seed=1)
    assert auc > 0.8, auc  # measured 0.88 after 300 steps
    assert 0.4 < chance < 0.6, chance


def behaviour_accuracy(model, corpus: TransitionCorpus) -> float:
    """Nearest-centroid clip classification of B latents, centroids from alternate 2 s segments."""
    with torch.no_grad():
        z = model.backward(torch.from_numpy(corpus.obs)).numpy()
    clip = np.searchsorted(corpus.clip_starts, np.arange(len(z)), side="right") - 1
    fit = (np.arange(len(z)) // 100) % 2 == 0
    centroids = np.stack([z[fit & (clip == c)].mean(axis=0) for c in range(len(corpus.clip_names))])
    return float(np.mean(np.argmax(z[~fit] @ centroids.T, axis=1) == clip[~fit]))


def test_fb_latents_separate_behaviours(reference_corpus, trained, untrained):
    accuracy = behaviour_accuracy(trained[0], reference_corpus)
    baseline = behaviour_accuracy(untrained[0], reference_corpus)
    assert accuracy > 0.78, accuracy  # measured 0.82 (untrained 0.67)
    assert accuracy > baseline + 0.1, (accuracy, baseline)


def test_fb_latents_lie_on_the_sphere(reference_corpus, trained):
    source_z = trained[0].backward(torch.from_numpy(reference_corpus.obs[:100])).detach().numpy()
    np.testing.assert_allclose(np.linalg.norm(source_z, axis=1), 16.0, rtol=1e-5)


@pytest.fixture(scope="module")
def synthetic_corpus(builder) -> TransitionCorpus:
    motions = [(kind, *synthetic_g1_motion(kind, 4.0)) for kind in ("march", "wave")]
    return TransitionCorpus.from_motions(builder, motions)


def test_training_is_byte_deterministic(synthetic_corpus, tmp_path):
    config = FBTrainingConfig(steps=5, batch_size=64)
    files = []
    for run, seed in (("a", 0), ("b", 0), ("c", 1)):
        model, _ = train_fb(synthetic_corpus, dataclasses.replace(config, seed=seed))
        files.append(save_backward_model(model.backward, tmp_path / run, {"seed": seed}).read_bytes())
    assert files[0] == files[1]
    assert files[0] != files[2]


def test_fb_checkpoint_round_trip(synthetic_corpus, tmp_path):
    model, _ = train_fb(synthetic_corpus, FBTrainingConfig(steps=3, batch_size=32))
    save_backward_model(model.backward, tmp_path, {"z_dim": 256})
    source = load_source("fb-offline", tmp_path)
    with torch.no_grad():
        expected = model.backward(torch.from_numpy(synthetic_corpus.obs[:50])).numpy()
    np.testing.assert_array_equal(source.backward(synthetic_corpus.obs[:50]), expected)


def write_bfm_zero_release(root: Path, seed: int = 0, z_dim: int = 256) -> dict[str, np.ndarray]:
    """A checkpoint in BFM-Zero's release layout with random weights and the extra modules it carries."""
    from safetensors.numpy import save_file

    rng = np.random.default_rng(seed)
    tensors = {
        "_backward_map.net.0.weight": rng.normal(0, 0.05, (256, 527)),
        "_backward_map.net.0.bias": rng.normal(0, 0.1, 256),
        "_backward_map.net.1.weight": rng.uniform(0.5, 1.5, 256),
        "_backward_map.net.1.bias": rng.normal(0, 0.1, 256),
        "_backward_map.net.3.weight": rng.normal(0, 0.05, (z_dim, 256)),
        "_backward_map.net.3.bias": rng.normal(0, 0.1, z_dim),
        "_forward_map.net.0.weight": rng.normal(0, 0.05, (64, 64)),  # ignored
        "_actor.policy.0.weight": rng.normal(0, 0.05, (29, 64)),  # ignored
    }
    for block, dim in (("state", 64), ("privileged_state", 463)):
        prefix = f"_obs_normalizer._normalizers.{block}._normalizer."
        tensors[prefix + "running_mean"] = rng.normal(0, 0.5, dim)
        tensors[prefix + "running_var"] = rng.uniform(0.05, 2.0, dim)
        tensors[prefix + "num_batches_tracked"] = np.array(1234, dtype=np.int64)
    tensors = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in tensors.items()}
    folder = root / "model" / "checkpoint" / "model"
    folder.mkdir(parents=True)
    save_file(tensors, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"model": {"archi": {"z_dim": z_dim}}}))
    (folder / "init_kwargs.json").write_text(json.dumps({"obs_space": {}, "action_dim": 29}))
    return tensors


def reference_backward(tensors: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """BFM-Zero's B written out in numpy: BN running stats per block -> Linear -> LN -> tanh -> Linear -> sqrt(d)-normalise."""
    parts = []
    for block, cols in (("state", slice(0, 64)), ("privileged_state", slice(64, 527))):
        prefix = f"_obs_normalizer._normalizers.{block}._normalizer."
        parts.append(
            (obs[:, cols] - tensors[prefix + "running_mean"]) / np.sqrt(tensors[prefix + "running_var"] + 1e-5)
        )
    x = np.concatenate(parts, axis=1).astype(np.float64)
    h = x @ tensors["_backward_map.net.0.weight"].T + tensors["_backward_map.net.0.bias"]
    h = (h - h.mean(axis=1, keepdims=True)) / np.sqrt(h.var(axis=1, keepdims=True) + 1e-5)
    h = np.tanh(h * tensors["_backward_map.net.1.weight"] + tensors["_backward_map.net.1.bias"])
    z = h @ tensors["_backward_map.net.3.weight"].T + tensors["_backward_map.net.3.bias"]
    return np.sqrt(z.shape[1]) * z / np.linalg.norm(z, axis=1, keepdims=True)


def test_bfm_zero_checkpoint_in_release_layout(tmp_path, synthetic_corpus):
    tensors = write_bfm_zero_release(tmp_path)
    source = load_source("bfm-zero", tmp_path)
    obs = synthetic_corpus.obs[::7]
    np.testing.assert_allclose(source.backward(obs), reference_backward(tensors, obs), atol=2e-4)
    # the folder holding model.safetensors and the file itself name the same checkpoint
    inner = tmp_path / "model" / "checkpoint" / "model"
    np.testing.assert_array_equal(
        load_source("bfm-zero", inner / "model.safetensors").backward(obs), source.backward(obs)
    )


def test_bad_checkpoints_are_refused(tmp_path):
    with pytest.raises(InputError, match="no BFM checkpoint"):
        load_backward_model(tmp_path)
    tensors = write_bfm_zero_release(tmp_path / "a")
    from safetensors.numpy import save_file

    broken = tmp_path / "b" / "model.safetensors"
    broken.parent.mkdir()
    save_file({k: v for k, v in tensors.items() if "net.3" not in k}, str(broken))
    with pytest.raises(InputError, match=r"missing backward-map keys.*net\.3\.weight"):
        load_backward_model(broken)
    config = tmp_path / "a" / "model" / "checkpoint" / "model" / "config.json"
    config.write_text(json.dumps({"z_dim": 128}))
    with pytest.raises(InputError, match="z_dim 128 disagrees"):
        load_backward_model(tmp_path / "a")
    with pytest.raises(ConfigError, match="choices"):
        load_source("metamotivo", tmp_path / "a")


# ----------------------------------------------------------------------------------- prompting
@pytest.fixture(scope="module")
def prompt_source(tmp_path_factory):
    root = tmp_path_factory.mktemp("bfm_zero")
    write_bfm_zero_release(root, seed=3)
    return load_source("bfm-zero", root)


def test_tracking_latent_window_one_is_next_frame(prompt_source, synthetic_corpus):
    b = prompt_source.backward(synthetic_corpus.obs[:40])
    np.testing.assert_allclose(tracking_latents(b), np.concatenate([b[1:], b[-1:]]), atol=1e-5)
    mean3 = tracking_latents(b, window=3)
    expected = b[1:4].mean(axis=0)
    np.testing.assert_allclose(mean3[0], 16 * expected / np.linalg.norm(expected), atol=1e-4)
    discounted = tracking_latents(b, window=3, discount=0.5)
    expected = b[1] + 0.5 * b[2] + 0.25 * b[3]
    np.testing.assert_allclose(discounted[0], 16 * expected / np.linalg.norm(expected), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(mean3, axis=1), 16.0, rtol=1e-5)
    with pytest.raises(InputError, match="window"):
        tracking_latents(b, window=0)


def test_goal_latent_ignores_velocities(prompt_source, synthetic_corpus):
    obs = synthetic_corpus.obs[10].copy()
    moved = obs.copy()
    for block in VELOCITY_BLOCKS:
        moved[OBS_BLOCKS[block]] += 3.0
    z = goal_latent(prompt_source, obs)
    assert z.shape == (256,)
    np.testing.assert_array_equal(z, goal_latent(prompt_source, moved))
    other_pose = obs.copy()
    other_pose[OBS_BLOCKS["dof_pos"]] += 0.5
    assert np.linalg.norm(goal_latent(prompt_source, other_pose) - z) > 0.1


def test_reward_latent_weights_high_rewards(prompt_source, synthetic_corpus):
    b = prompt_source.backward(synthetic_corpus.obs[:200])
    rewards = np.zeros(200)
    rewards[17] = 1.0
    sharp = reward_latent(b, rewards, temperature=100.0)
    np.testing.assert_allclose(sharp, b[17], atol=1e-3)
    rewards = np.linspace(0.0, 1.0, 200)
    z = reward_latent(b, rewards, temperature=10.0)
    weights = np.exp(10 * rewards) / np.exp(10 * rewards).sum()
    expected = (weights * rewards) @ b
    np.testing.assert_allclose(z, 16 * expected / np.linalg.norm(expected), atol=1e-4)

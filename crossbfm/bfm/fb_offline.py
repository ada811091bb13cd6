"""The embedded source model: a forward-backward representation of the corpus' own behaviour.

Touati & Ollivier (2021) factor the successor measure of a policy,
``M(s, ds') = sum_t gamma^t P(s_{t+1} in ds' | s_0 = s) ~ F(s)^T B(s') rho(ds')``, and learn it
with the measure-valued TD loss against target networks ``F'``, ``B'`` on transitions
``(s, s')`` and states ``s''`` drawn from the data ``rho``::

    L_FB = E[(F(s)^T B(s'') - gamma F'(s')^T B'(s''))^2] - 2 E[F(s)^T B(s')]
    L_ortho = E[(B(s)^T B(s''))^2] - E[B(s)^T B(s)]

Here the policy is the behaviour in the corpus (policy evaluation, no actions): ``F`` takes the
state only, ``B`` has BFM-Zero's input and architecture (:class:`BackwardModel`), ``d = 256``,
transitions are 50 Hz steps of the retargeted G1 motion. The batch's next states serve as the
``s''`` sample (off-diagonal terms), as in the FB reference implementation.

Determinism: a seeded ``torch.Generator`` draws every batch, ``torch.use_deterministic_algorithms``
is on and the thread count is fixed while training, so the same corpus and config give
byte-identical weights.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crossbfm.bfm.configs import FBTrainingConfig
from crossbfm.bfm.g1_obs import OBS_DIM, G1ObservationBuilder, resample_motion
from crossbfm.errors import InputError


@dataclass(frozen=True)
class TransitionCorpus:
    """Observations of every clip at the control rate, concatenated.

    Attributes:
        obs: (N, 527) float32 observations.
        clip_names: (C,) names, in order.
        clip_starts: (C + 1,) row where each clip starts (last = N).
    """

    obs: np.ndarray
    clip_names: tuple[str, ...]
    clip_starts: np.ndarray

    @classmethod
    def from_motions(
        cls, builder: G1ObservationBuilder, motions: Sequence[tuple[str, np.ndarray, np.ndarray, float]]
    ) -> TransitionCorpus:
        """From ``(clip, qpos (T, 36), qvel (T, 35), fps)`` motions, resampled to ``builder.config.rate_hz``."""
        blocks, names, starts = [], [], [0]
        for clip, qpos, qvel, fps in motions:
            try:
                obs = builder.build(*resample_motion(qpos, qvel, fps, builder.config.rate_hz))
            except InputError as exc:
                raise InputError(f"clip {clip!r} robot g1: {exc}") from None
            blocks.append(obs)
            names.append(clip)
            starts.append(starts[-1] + len(obs))
        if not blocks:
            raise InputError("the FB corpus is empty: no G1 motion to train on")
        return cls(np.concatenate(blocks), tuple(names), np.asarray(starts, dtype=np.int64))

    def transition_rows(self) -> np.ndarray:
        """(M,) rows ``i`` whose successor ``i + 1`` is in the same clip."""
        last_rows = self.clip_starts[1:] - 1
        valid = np.ones(len(self.obs), dtype=bool)
        valid[last_rows] = False
        return np.flatnonzero(valid)


def fb_losses(forward_map, backward_map, target_forward, target_backward, obs, next_obs, discount: float):
    """``(fb_loss, orthonormality_loss)`` of one batch of normalised (B, 527) transitions."""
    import torch

    f = forward_map(obs)  # (B, d)
    b = backward_map(next_obs)  # (B, d)
    with torch.no_grad():
        target_m = target_forward(next_obs) @ target_backward(next_obs).T  # (B, B)
    diff = f @ b.T - discount * target_m
    off_diagonal = ~torch.eye(len(obs), dtype=torch.bool)
    fb_loss = 0.5 * diff[off_diagonal].pow(2).mean() - 2.0 * torch.diagonal(diff).mean()
    cov = b @ b.T
    ortho_loss = cov[off_diagonal].pow(2).mean() - torch.diagonal(cov).mean()
    return fb_loss, ortho_loss


@dataclass
class FBModel:
    """A trained pair: ``backward`` (:class:`BackwardModel`, includes the normaliser) and ``forward``."""

    backward: object
    forward: object

    def forward_embedding(self, obs: np.ndarray) -> np.ndarray:
        """F (N, d) of raw observations (N, 527)."""
        import torch

        with torch.no_grad():
            x = self.backward._obs_normalizer(torch.from_numpy(np.asarray(obs, dtype=np.float32)))
            return self.forward(x).numpy()


def train_fb(corpus: TransitionCorpus, config: FBTrainingConfig, show_progress: bool = False):
    """Train F and B on the corpus; returns ``(FBModel, metrics)`` with the final losses."""
    import torch
    from rich.progress import track

    from crossbfm.bfm.networks import BackwardModel, ForwardMap
    from crossbfm.determinism import DeterministicTorch

    rows = corpus.transition_rows()
    if len(rows) < 2:
        raise InputError(f"the FB corpus has {len(rows)} transitions; need at least 2 (clips {corpus.clip_names})")
    batch_size = min(config.batch_size, len(rows))
    with DeterministicTorch(config.threads):
        torch.manual_seed(config.seed)
        generator = torch.Generator().manual_seed(config.seed)
        obs = torch.from_numpy(corpus.obs)
        backward = BackwardModel(obs_dim=OBS_DIM, hidden_dim=config.backward_hidden_dim, z_dim=config.z_dim)
        backward._obs_normalizer.set_statistics(obs)
        for block in backward._obs_normalizer._normalizers.values():
            block._normalizer.running_var.clamp_(min=config.normalizer_min_var)
        backward.eval()  # the normaliser stays at the corpus statistics
        normalize = backward._obs_normalizer
        forward = ForwardMap(OBS_DIM, config.forward_hidden_dim, config.z_dim, config.forward_hidden_layers)
        target_backward = copy.deepcopy(backward._backward_map).requires_grad_(False)
        target_forward = copy.deepcopy(forward).requires_grad_(False)
        params = list(backward._backward_map.parameters()) + list(forward.parameters())
        optimizer = torch.optim.Adam(params, lr=config.learning_rate)
        rows_t = torch.from_numpy(rows)
        with torch.no_grad():
            normalized = normalize(obs)
        steps = range(config.steps)
        if show_progress:
            steps = track(steps, description="training FB (fb-offline)", transient=True)
        fb_value = ortho_value = float("nan")
        for _ in steps:
            picked = rows_t[torch.randint(len(rows_t), (batch_size,), generator=generator)]
            fb_loss, ortho_loss = fb_losses(
                forward,
                backward._backward_map,
                target_forward,
                target_backward,
                normalized[picked],
                normalized[picked + 1],
                config.discount,
            )
            loss = fb_loss + config.orthonormality_coef * ortho_loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            with torch.no_grad():
                for net, target in ((backward._backward_map, target_backward), (forward, target_forward)):
                    for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                        tp.lerp_(p, config.target_tau)
            fb_value, ortho_value = float(fb_loss.detach()), float(ortho_loss.detach())
    model = FBModel(backward=backward.eval(), forward=forward.eval())
    metrics = {
        "fb_loss": fb_value,
        "orthonormality_loss": ortho_value,
        "transitions": int(len(rows)),
        "states": int(len(corpus.obs)),
        "steps": config.steps,
    }
    return model, metrics


def future_ranking_auc(
    model: FBModel, corpus: TransitionCorpus, horizon_steps: int, num_pairs: int, seed: int
) -> float:
    """P(F(s_t).B(s_{t+k}) > F(s_t).B(s_rand)), k ~ U{1..horizon_steps} in the same clip, s_rand ~ corpus."""
    import torch

    rng = np.random.default_rng(seed)
    clip_of_row = np.searchsorted(corpus.clip_starts, np.arange(len(corpus.obs)), side="right") - 1
    anchors = rng.integers(0, len(corpus.obs), size=4 * num_pairs)
    offsets = rng.integers(1, horizon_steps + 1, size=len(anchors))
    future = anchors + offsets
    same_clip = (future < len(corpus.obs)) & (
        clip_of_row[np.minimum(future, len(corpus.obs) - 1)] == clip_of_row[anchors]
    )
    anchors, future = anchors[same_clip][:num_pairs], future[same_clip][:num_pairs]
    if len(anchors) == 0:
        raise InputError(f"no clip in the corpus is longer than one step (clips {corpus.clip_names})")
    negatives = rng.integers(0, len(corpus.obs), size=len(anchors))
    f = model.forward_embedding(corpus.obs[anchors])
    with torch.no_grad():
        b_future = model.backward(torch.from_numpy(corpus.obs[future])).numpy()
        b_random = model.backward(torch.from_numpy(corpus.obs[negatives])).numpy()
    positive = np.sum(f * b_future, axis=1)
    negative = np.sum(f * b_random, axis=1)
    return float(np.mean(positive > negative) + 0.5 * np.mean(positive == negative))

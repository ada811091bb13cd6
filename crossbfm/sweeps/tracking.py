"""The corruption sweep's closed-loop tracking columns (deployment regime).

For one grid point, the robot's latent-conditioned tracker (the tracker stage's) is rolled out on
the validation clips with randomisation and noise off (:class:`crossbfm.evaluate.rollout.TrackerRollout`),
fed the encoder's latents on the *corrupted* canonical input, resampled to the 50 Hz control rate
like the tracker's own references. The reference it is scored against is the clean one (the motion
the faulty retargeter was meant to produce), so the figures tell how much a corruption of the
encoder's input costs the closed loop. The ``clean`` point also rolls out the two baselines the
paper's gap closed ``(random - inferred) / (random - oracle)`` needs: the oracle G1 labels z* and a
random direction on the radius-16 sphere held per clip (the evaluate stage's ``random_held``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crossbfm.sweeps.report import INFERRED_FEED, ORACLE_FEED, RANDOM_FEED


def latent_feeds(
    inferred: Sequence[np.ndarray], oracle: Sequence[np.ndarray], *, baselines: bool, seed: int
) -> dict[str, np.ndarray]:
    """``feed -> (N, d)`` latent table over the rollout corpus rows (clips in order, 50 Hz).

    Args:
        inferred: Per clip, the encoder's latents on the corrupted input ``(T_i, d)``.
        oracle: Per clip, the references' z* ``(T_i, d)`` (same lengths).
        baselines: Add the oracle and the held random direction (the ``clean`` point does).
    """
    from crossbfm.evaluate.probe import random_latents

    for i, (z_hat, z_star) in enumerate(zip(inferred, oracle, strict=True)):
        if z_hat.shape != z_star.shape:
            raise ValueError(f"clip {i}: inferred latents {z_hat.shape} and reference latents {z_star.shape} differ")
    feeds = {INFERRED_FEED: np.concatenate(inferred)}
    if baselines:
        held = random_latents(len(oracle), dim=oracle[0].shape[1], seed=seed)
        feeds[ORACLE_FEED] = np.concatenate(oracle)
        feeds[RANDOM_FEED] = np.concatenate([np.repeat(held[i : i + 1], len(z), axis=0) for i, z in enumerate(oracle)])
    return feeds


def track_feeds(
    robot, policy_file: Path, corpus_file: Path, feeds: Mapping[str, np.ndarray], *, device: str
) -> dict[str, dict[str, Any]]:
    """Roll the tracker out over every clip of ``corpus_file`` once per feed.

    Returns:
        ``feed -> {"summary": step-weighted joint MAE [rad], mpjpe_local [m], fall rate over the
        clips, "per_clip": each clip's figures}``.
    """
    import torch

    from crossbfm.evaluate.rollout import TrackerRollout, summarise

    rollout = TrackerRollout(robot, policy_file, corpus_file, device=device)
    try:
        if rollout.conditioning != "latent":
            raise ValueError(f"{policy_file}: the sweep's tracking columns need a latent-conditioned tracker")
        results = {}
        for feed, table in feeds.items():
            rollout.latent_table[:] = torch.as_tensor(table, dtype=torch.float32, device=rollout.device)
            per_clip = rollout.run().clips
            results[feed] = {"summary": summarise(per_clip), "per_clip": [r.__dict__ for r in per_clip]}
    finally:
        rollout.close()
    return results

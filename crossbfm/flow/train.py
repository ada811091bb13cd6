"""Training of the latent generator: masked conditional flow matching over latent chunks.

Each step draws ``batch_chunks`` chunks (a training clip uniformly, then a start), noise
``eps ~ N(0, I)`` and a flow time ``t = sigmoid(n)``, ``n ~ N(0, 1)`` (logit-normal), forms the
straight interpolant ``z_t = (1 - t) eps + t z_1`` and regresses the velocity field onto
``z_1 - eps`` (mean squared error per latent dimension). The model predicts the clean chunk
(:class:`~crossbfm.flow.model.VelocityField`), so its velocity error is the clean-chunk error over
``1 - t``; where ``1 - t`` is below :data:`MIN_REMAINING_TIME` (0.05: the last time 20 sampling
steps visit) the error is weighed as if it were 0.05, so the rare draws of t near 1 do not blow up
the loss. The conditions are masked: each of mode,
history and motion is dropped independently per chunk with probability ``condition_dropout``
(0.1), and history frames before the clip's start are masked out of the memory. AdamW, gradient
clipping, constant learning rate.

An *epoch* here is ``steps_per_epoch`` optimisation steps (chunks are drawn at random, so there is
no pass over the data); the resumable checkpoint (:mod:`crossbfm.encoder.checkpoint`) is written
after each one. Everything random in step ``s`` derives from ``(seed, s)``, so a run resumed after
epoch ``k`` repeats the uninterrupted run exactly.

Under ``torchrun`` the same function trains data-parallel (:mod:`crossbfm.distributed`): every one
of the ``W`` processes draws the same global batch of ``W x batch_chunks`` chunks with their noise,
times and dropout, and computes the loss on its share, so ``W`` processes follow one process with
``W`` times the batch; the checkpoint records the global batch and resumes under any world size
that keeps it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from crossbfm.distributed import DataParallel, data_parallel, unwrapped
from crossbfm.encoder.checkpoint import load_training_state, save_training_state
from crossbfm.encoder.train import epoch_progress, resolve_device
from crossbfm.errors import ConfigError
from crossbfm.flow.dataset import ChunkBatch, ChunkSampler, FlowCorpus
from crossbfm.flow.model import FlowConfig, VelocityField

CHECKPOINT_NAME = "training_state.safetensors"
MIN_REMAINING_TIME = 0.05
"""Floor of ``1 - t`` in the loss's weighing of the velocity error (the clean-chunk error over ``1 - t``)."""
TRAIN_STREAM, HELD_OUT_STREAM = 0, 1
"""Random streams: ``(seed, TRAIN_STREAM, step)`` for training steps, ``(seed, HELD_OUT_STREAM)`` for
the held-out loss's fixed chunks, noise and times."""


@dataclass(frozen=True, kw_only=True)
class FlowTrainConfig:
    """Optimisation settings of the flow model (the stage's presets fill them)."""

    epochs: int
    steps_per_epoch: int
    batch_chunks: int
    learning_rate: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0
    condition_dropout: float = 0.1
    held_out_chunks: int = 32
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "batch_chunks", "held_out_chunks"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"flow training {name}={getattr(self, name)} must be positive")
        if not 0.0 <= self.condition_dropout < 1.0:
            raise ConfigError(f"flow condition_dropout={self.condition_dropout} must be in [0, 1)")

    def to_json(self) -> str:
        """What a checkpoint must match to be resumed: all but ``epochs`` (a run can be extended) and ``device``."""
        kept = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("epochs", "device")}
        return json.dumps(kept, sort_keys=True)


@dataclass(frozen=True)
class FlowTrainResult:
    model: VelocityField
    history: list[dict[str, Any]]
    """One record per epoch: ``epoch``, ``train_loss`` and (with held-out clips) ``held_out_loss``."""
    resumed_from_epoch: int
    batch_chunks: int
    """Chunks per optimisation step over all processes (``batch_chunks`` x world size)."""


def seeded_generator(*entropy: int) -> torch.Generator:
    """A CPU generator seeded from ``entropy`` (for one step's noise, times and dropout)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(entropy)).generate_state(1)[0]))


def flow_matching_loss(
    model: torch.nn.Module,
    batch: ChunkBatch,
    generator: torch.Generator,
    condition_dropout: float,
    rows: slice = slice(None),
) -> torch.Tensor:
    """Conditional flow-matching loss of ``rows`` of one batch (randomness from ``generator``).

    ``model`` is the velocity field (or DDP around it); ``generator`` draws the noise, times and
    dropout of every chunk of ``batch``, so each data-parallel process takes its ``rows`` of the
    same draws; the loss is computed on the model's device."""
    device = next(model.parameters()).device
    count = len(batch.target)
    noise = torch.randn(batch.target.shape, generator=generator)[rows].to(device)
    t = torch.sigmoid(torch.randn(count, generator=generator))[rows].to(device)
    keep = (torch.rand(3, count, generator=generator) >= condition_dropout)[:, rows].to(device)
    batch = batch.rows(rows).to(device)
    t_ = t[:, None, None]
    z_t = (1.0 - t_) * noise + t_ * batch.target
    condition = batch.condition.dropped(keep[0], keep[1], keep[2], unwrapped(model).config.null_mode)
    velocity_error = model(z_t, t, condition) - (batch.target - noise)
    # = |z_1_hat - z_1| / (1 - t): where 1 - t < MIN_REMAINING_TIME, weighed as if it were that floor
    weight = (1.0 - t_) / (1.0 - t_).clamp_min(MIN_REMAINING_TIME)
    return torch.mean((weight * velocity_error) ** 2)


def held_out_loss(model: VelocityField, sampler: ChunkSampler, config: FlowTrainConfig, device: torch.device) -> float:
    """The flow loss on fixed chunks, noise and times of the held-out clips, every condition given."""
    rng = np.random.default_rng([config.seed, HELD_OUT_STREAM])
    batch = sampler.batch(sampler.draw(rng, config.held_out_chunks)).to(device)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        loss = flow_matching_loss(model, batch, seeded_generator(config.seed, HELD_OUT_STREAM), 0.0)
    model.train(was_training)
    return float(loss)


def train_flow(
    corpus: FlowCorpus,
    model_config: FlowConfig,
    config: FlowTrainConfig,
    run_dir: Path,
    *,
    progress: bool = False,
    on_epoch_end: Callable[[dict[str, Any]], None] | None = None,
) -> FlowTrainResult:
    """Train (or continue) the velocity field; the checkpoint in ``run_dir`` is kept after each epoch.

    A checkpoint is resumed when its model and training configuration and training clips match
    (else :class:`InputError`); give each corpus its own ``run_dir`` (the stage keys it by content).
    """
    with data_parallel(resolve_device(config.device, "flow")) as parallel:
        return _train_flow(corpus, model_config, config, run_dir, parallel, progress, on_epoch_end)


def _train_flow(
    corpus: FlowCorpus,
    model_config: FlowConfig,
    config: FlowTrainConfig,
    run_dir: Path,
    parallel: DataParallel,
    progress: bool,
    on_epoch_end: Callable[[dict[str, Any]], None] | None,
) -> FlowTrainResult:
    device = parallel.device
    torch.manual_seed(config.seed)
    model = VelocityField(model_config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    sampler = ChunkSampler(
        corpus,
        corpus.train_clips,
        model_config.modes,
        chunk_frames=model_config.chunk_frames,
        history_frames=model_config.history_frames,
    )
    held_out_clips = corpus.clips_with_chunks(corpus.validation_clips, model_config.chunk_frames)
    held_out = (
        ChunkSampler(
            corpus,
            held_out_clips,
            model_config.modes,
            chunk_frames=model_config.chunk_frames,
            history_frames=model_config.history_frames,
        )
        if held_out_clips
        else None
    )
    configs = {
        "model_config": model_config.to_json(),
        # the global batch: a checkpoint resumes under another world size with the same one
        "train_config": dataclasses.replace(config, batch_chunks=config.batch_chunks * parallel.world_size).to_json(),
        "data": json.dumps({"train_clips": list(sampler.clips)}),
    }
    checkpoint = run_dir / CHECKPOINT_NAME
    first_epoch, history = 0, []
    if checkpoint.exists():
        first_epoch, history = load_training_state(checkpoint, model, optimizer, configs=configs)
    model.train()
    trained = parallel.wrap(model)
    global_batch = config.batch_chunks * parallel.world_size
    with epoch_progress(progress and parallel.is_main, config.epochs, first_epoch, "flow") as advance:
        for epoch in range(first_epoch, config.epochs):
            total = 0.0
            for step in range(epoch * config.steps_per_epoch, (epoch + 1) * config.steps_per_epoch):
                picks = sampler.draw(np.random.default_rng([config.seed, TRAIN_STREAM, step]), global_batch)
                batch = sampler.batch(picks)
                generator = seeded_generator(config.seed, TRAIN_STREAM, step)
                loss = flow_matching_loss(
                    trained, batch, generator, config.condition_dropout, parallel.share(global_batch)
                )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
                optimizer.step()
                total += float(loss.detach())
            # each rank's mean is over an equal share, so the mean of the ranks' is the global one
            rank_loss = torch.tensor(total / config.steps_per_epoch, dtype=torch.float64)
            mean_loss = float(parallel.all_sum(rank_loss)) / parallel.world_size
            record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": mean_loss}
            if held_out is not None:
                record["held_out_loss"] = held_out_loss(model, held_out, config, device)
            history.append(record)
            if parallel.is_main:
                save_training_state(checkpoint, model, optimizer, epoch=epoch + 1, history=history, configs=configs)
            parallel.barrier()
            advance(record["train_loss"])
            if on_epoch_end is not None:
                on_epoch_end(record)
    return FlowTrainResult(model.eval(), history, first_epoch, global_batch)

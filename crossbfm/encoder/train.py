"""Distillation of the G1 latents into the cross-embodiment encoder.

Loss ``mean(1 - cos(z_hat, z*))`` over the valid frames of each batch (22 windows x R robots by
default), AdamW (lr 2e-4, weight decay 1e-4), gradient-norm clipping at 1.0, constant learning
rate. The run is a pure function of (corpus, configs, seed): initial weights come from
``torch.manual_seed(seed)`` and the window order of epoch ``e`` from ``(seed, e)``; dropout is 0.
So a run resumed from the checkpoint written after epoch ``k`` repeats the uninterrupted run.

Under ``torchrun`` the same function trains data-parallel (:mod:`crossbfm.distributed`): each of
the ``W`` processes takes its share of a global batch of ``W x batch_windows`` windows, so ``W``
processes follow one process with ``W`` times the batch; the checkpoint records that global batch
and resumes under any world size that keeps it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch.nn import functional as F

from crossbfm.distributed import DataParallel, data_parallel
from crossbfm.encoder.checkpoint import load_training_state, save_training_state
from crossbfm.encoder.dataset import ClipSpan, EncoderCorpus, MultiRobotWindowDataset, WindowBatch
from crossbfm.encoder.metrics import evaluate_encoder, summarise
from crossbfm.encoder.model import CrossEmbodimentEncoder, EncoderConfig
from crossbfm.errors import ConfigError

CHECKPOINT_NAME = "training_state.safetensors"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Optimisation settings. ``epochs=400`` is the paper's budget; the stage default is smaller."""

    epochs: int = 400
    batch_windows: int = 22
    window_frames: int = 64
    learning_rate: float = 2e-4
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0
    validate_every_epochs: int = 10
    context_frames: int = 64
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    max_steps: int | None = None
    """Stop after this many optimizer steps, within the last epoch (``None``: every batch of every
    epoch). Data scaling uses it to train a subset to the full corpus's step count."""

    def __post_init__(self) -> None:
        for name in (
            "epochs",
            "batch_windows",
            "window_frames",
            "validate_every_epochs",
            "context_frames",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"encoder training {name}={getattr(self, name)} must be positive")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"encoder training max_steps={self.max_steps} must be positive")

    def to_json(self) -> str:
        """What a checkpoint must match to be resumed. Left out: ``epochs`` (the learning rate is
        constant, so a finished run can be extended) and ``device`` (where it runs)."""
        kept = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("epochs", "device")}
        return json.dumps(kept, sort_keys=True)


def resolve_device(choice: Literal["auto", "cpu", "cuda"], stage: str = "encoder") -> torch.device:
    """``auto``: the GPU when torch sees one, else the CPU (``stage`` names the parameter in errors)."""
    if choice == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{stage} device='cuda' but torch sees no GPU; use device='auto' or 'cpu'")
    return torch.device("cuda" if choice != "cpu" and torch.cuda.is_available() else "cpu")


@dataclass(frozen=True)
class TrainResult:
    model: CrossEmbodimentEncoder
    history: list[dict[str, Any]]
    """One record per epoch: ``epoch``, ``train_loss`` and, on validation epochs, ``validation``."""
    resumed_from_epoch: int
    windows_per_epoch: int
    optimizer_steps: int
    """AdamW steps taken in all, read from the optimizer's state (resumed runs included)."""


def train_epoch(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batches: Iterable[WindowBatch],
    config: TrainConfig,
    parallel: DataParallel,
    robots: int,
) -> float:
    """One pass over global batches (``robots`` rows per window), each rank on its share;
    returns the frame-weighted mean training loss over all ranks."""
    model.train()
    sums = torch.zeros(2, dtype=torch.float64)  # summed loss, frames: this rank's
    for batch in batches:
        windows = parallel.share(batch.valid.shape[0] // robots)
        rows = slice(windows.start * robots, windows.stop * robots)
        batch = WindowBatch(batch.features[rows], batch.labels[rows], batch.valid[rows]).to(parallel.device)
        cosine = F.cosine_similarity(model(batch.features, batch.valid), batch.labels, dim=-1)
        loss_sum = (1.0 - cosine)[batch.valid].sum()
        count = int(batch.valid.sum())
        loss = parallel.global_mean_loss(loss_sum, count)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
        optimizer.step()
        sums += torch.tensor([float(loss_sum.detach()), count], dtype=torch.float64)
    total, frames = parallel.all_sum(sums).tolist()
    return total / frames


def train_encoder(
    corpus: EncoderCorpus,
    model_config: EncoderConfig,
    config: TrainConfig,
    run_dir: Path,
    *,
    train_robots: Sequence[str],
    eval_robots: Sequence[str],
    spans: Sequence[ClipSpan] | None = None,
    progress: bool = False,
    on_epoch_end: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train (or continue training) one encoder; the checkpoint in ``run_dir`` is kept after each epoch.

    A checkpoint in ``run_dir`` is resumed when its model/training configuration, robots and
    spans match (else :class:`InputError`); it does not record the corpus values, so give each
    corpus its own ``run_dir`` (the stage names it by the upstream keys).

    Args:
        train_robots: robots whose windows are trained on (all share each window's G1 label).
        eval_robots: robots scored on the validation clips every ``validate_every_epochs`` epochs
            and after the last one (leave-one-robot-out evaluates a robot it did not train on).
        spans: training frames (default: every training clip whole; data-scaling subsets pass less).
        on_epoch_end: called with each new history record after its checkpoint is written.
    """
    with data_parallel(resolve_device(config.device)) as parallel:
        return _train(
            corpus, model_config, config, run_dir, parallel, train_robots, eval_robots, spans, progress, on_epoch_end
        )


def _train(
    corpus: EncoderCorpus,
    model_config: EncoderConfig,
    config: TrainConfig,
    run_dir: Path,
    parallel: DataParallel,
    train_robots: Sequence[str],
    eval_robots: Sequence[str],
    spans: Sequence[ClipSpan] | None,
    progress: bool,
    on_epoch_end: Callable[[dict[str, Any]], None] | None,
) -> TrainResult:
    device = parallel.device
    torch.manual_seed(config.seed)
    model = CrossEmbodimentEncoder(model_config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    dataset = MultiRobotWindowDataset(
        corpus,
        train_robots,
        corpus.full_spans() if spans is None else spans,
        window_frames=config.window_frames,
        seed=config.seed,
    )
    configs = {
        "model_config": model_config.to_json(),
        # the global batch: a checkpoint resumes under another world size with the same one
        "train_config": dataclasses.replace(config, batch_windows=config.batch_windows * parallel.world_size).to_json(),
        "data": json.dumps(
            {
                "train_robots": list(train_robots),
                "spans": [dataclasses.astuple(s) for s in dataset.spans],
            }
        ),
    }
    checkpoint = run_dir / CHECKPOINT_NAME
    first_epoch, history = 0, []
    if checkpoint.exists():
        first_epoch, history = load_training_state(checkpoint, model, optimizer, configs=configs)
    trained = parallel.wrap(model)
    global_batch = config.batch_windows * parallel.world_size
    with epoch_progress(progress and parallel.is_main, config.epochs, first_epoch) as advance:
        for epoch in range(first_epoch, config.epochs):
            batches = dataset.batches(epoch, global_batch)
            if config.max_steps is not None:  # the step budget may end inside an epoch
                batches = itertools.islice(batches, max(0, config.max_steps - optimizer_steps(optimizer)))
            loss = train_epoch(trained, optimizer, batches, config, parallel, len(train_robots))
            record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": loss}
            if (epoch + 1) % config.validate_every_epochs == 0 or epoch + 1 == config.epochs:
                record["validation"] = _validate(model, corpus, eval_robots, config)
            history.append(record)
            if parallel.is_main:
                save_training_state(checkpoint, model, optimizer, epoch=epoch + 1, history=history, configs=configs)
            parallel.barrier()
            advance(loss)
            if on_epoch_end is not None:
                on_epoch_end(record)
    return TrainResult(model.eval(), history, first_epoch, len(dataset), optimizer_steps(optimizer))


def optimizer_steps(optimizer: torch.optim.Optimizer) -> int:
    """Steps an AdamW-style optimizer has taken (its per-parameter ``step`` count; 0 before the first)."""
    states = [s for s in optimizer.state.values() if "step" in s]
    return int(states[0]["step"]) if states else 0


def _validate(
    model: CrossEmbodimentEncoder, corpus: EncoderCorpus, robots: Sequence[str], config: TrainConfig
) -> dict[str, Any]:
    if not corpus.validation_clips:
        return {}
    tables = evaluate_encoder(model, corpus, robots, context_frames=config.context_frames, seed=config.seed)
    means = summarise(tables)
    return {"alignment": tables["alignment"], "loss": 1.0 - means["alignment_mean"]}


@contextmanager
def epoch_progress(
    enabled: bool, epochs: int, first_epoch: int, description: str = "encoder"
) -> Iterator[Callable[[float], None]]:
    """A rich progress bar over epochs (or nothing); yields ``advance(loss)``."""
    if not enabled:
        yield lambda loss: None
        return
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task(description, total=epochs, completed=first_epoch)
        yield lambda loss: bar.update(task, advance=1, description=f"{description} loss {loss:.4f}")

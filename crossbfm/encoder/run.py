"""Train, score and write one encoder variant: what one unit of the encoder stage does.

Files written to ``out_dir``:

* ``encoder.safetensors``: trained weights + configuration (:func:`crossbfm.encoder.load_encoder`);
* ``curves.mcap``: the training curve (:func:`write_curves`): channel ``/encoder/train`` (epoch,
  train loss) and ``/encoder/validation`` (epoch, validation loss, alignment per robot in the
  order of the channel's ``robots`` metadata); log time = epoch x 1 s;
* ``metrics.json``: the final alignment / agreement tables and their random-latent baselines,
  the optimizer steps taken and the windows per epoch.

A data-scaling variant with ``fraction_budget="steps"`` trains to the step count the full corpus
gets in ``config.epochs`` epochs (:func:`step_budget`): more epochs over its fewer windows, the
last one cut at the budget.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from crossbfm.datasets.mcap_io import Field, McapWriter, MessageType
from crossbfm.encoder.checkpoint import save_encoder
from crossbfm.encoder.dataset import ClipSpan, EncoderCorpus, MultiRobotWindowDataset
from crossbfm.encoder.metrics import evaluate_encoder, summarise
from crossbfm.encoder.model import parameter_count
from crossbfm.encoder.train import CHECKPOINT_NAME, TrainConfig, train_encoder
from crossbfm.encoder.variants import VariantSpec, scaling_spans

TRAIN_EPOCH = MessageType(
    "crossbfm.EncoderTrainEpoch",
    (
        Field("epoch", "int64"),
        Field("train_loss", "double", doc="mean(1 - cos) over the epoch's frames"),
    ),
    doc="One training epoch of an encoder variant.",
)
VALIDATION_EPOCH = MessageType(
    "crossbfm.EncoderValidationEpoch",
    (
        Field("epoch", "int64"),
        Field("loss", "double", doc="1 - mean alignment over the scored robots"),
        Field(
            "alignment",
            "double",
            repeated=True,
            doc="(R,) validation cosine to z*, robots as in metadata",
        ),
    ),
    doc="Validation of an encoder variant on the held-out clips.",
)
EPOCH_NS = 1_000_000_000


def write_curves(history: list[dict[str, Any]], robots: tuple[str, ...], path: Path) -> None:
    """The training curve as MCAP (one message per epoch; validation messages every N epochs)."""
    validated = [r for r in history if r.get("validation")]
    with McapWriter(path) as out:
        out.add_channel("/encoder/train", TRAIN_EPOCH)
        out.add_channel("/encoder/validation", VALIDATION_EPOCH, metadata={"robots": ",".join(robots)})
        for record in history:
            out.write(
                "/encoder/train",
                record["epoch"] * EPOCH_NS,
                {"epoch": record["epoch"], "train_loss": record["train_loss"]},
            )
        for record in validated:
            v = record["validation"]
            message = {
                "epoch": record["epoch"],
                "loss": v["loss"],
                "alignment": [v["alignment"][r] for r in robots],
            }
            out.write("/encoder/validation", record["epoch"] * EPOCH_NS, message)


def write_json(value: Any, path: Path) -> None:
    """Canonical, indented JSON written atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, sort_keys=True, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)


def step_budget(
    corpus: EncoderCorpus, spans: Sequence[ClipSpan], robots: Sequence[str], config: TrainConfig
) -> TrainConfig:
    """``config`` set to train on ``spans`` for as many optimizer steps as the full corpus gets.

    The full corpus takes ``epochs x ceil(windows / batch_windows)`` steps (window counts do not
    change between epochs); the subset runs ``ceil(steps / its steps per epoch)`` epochs with
    ``max_steps`` cutting the last one.
    """

    def steps_per_epoch(of: Sequence[ClipSpan]) -> int:
        windows = len(MultiRobotWindowDataset(corpus, robots, of, window_frames=config.window_frames, seed=config.seed))
        return math.ceil(windows / config.batch_windows)

    steps = config.epochs * steps_per_epoch(corpus.full_spans())
    return dataclasses.replace(config, epochs=math.ceil(steps / steps_per_epoch(spans)), max_steps=steps)


def run_variant(
    corpus: EncoderCorpus,
    spec: VariantSpec,
    config: TrainConfig,
    *,
    scratch_dir: Path,
    out_dir: Path,
    fps_hz: float,
    progress: bool = False,
) -> dict[str, Any]:
    """Train ``spec`` (resuming from ``scratch_dir`` if a checkpoint is there), write its files, return metrics.

    The checkpoint in ``scratch_dir`` is deleted once the files are written.
    """
    spans = None
    if spec.data_fraction is not None:
        spans = scaling_spans(corpus, spec.data_fraction, fps_hz=fps_hz, seed=config.seed)
        if spec.fraction_budget == "steps":
            config = step_budget(corpus, spans, spec.train_robots, config)
    result = train_encoder(
        corpus,
        spec.model,
        config,
        scratch_dir,
        train_robots=spec.train_robots,
        eval_robots=spec.eval_robots,
        spans=spans,
        progress=progress,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    save_encoder(result.model, out_dir / "encoder.safetensors")
    write_curves(result.history, spec.eval_robots, out_dir / "curves.mcap")
    tables: dict[str, Any] = {}
    if corpus.validation_clips:
        tables = evaluate_encoder(
            result.model,
            corpus,
            spec.eval_robots,
            context_frames=config.context_frames,
            seed=config.seed,
        )
    train_frames = sum(s.frames for s in (spans or corpus.full_spans()))
    metrics: dict[str, Any] = {
        "variant": spec.name,
        "train_robots": list(spec.train_robots),
        "eval_robots": list(spec.eval_robots),
        "hidden": spec.model.hidden,
        "causal": spec.model.causal,
        "parameters": parameter_count(result.model),
        "epochs": config.epochs,
        "context_frames": config.context_frames,
        "windows_per_epoch": result.windows_per_epoch,
        "optimizer_steps": result.optimizer_steps,
        "data_fraction": spec.data_fraction,
        "fraction_budget": spec.fraction_budget,
        "train_frames": train_frames,
        "train_loss": result.history[-1]["train_loss"],
        **tables,
        **summarise(tables),
    }
    held_out = sorted(set(spec.eval_robots) - set(spec.train_robots))
    if held_out and tables:
        metrics["held_out_robots"] = held_out
        metrics["held_out_alignment_mean"] = sum(tables["alignment"][r] for r in held_out) / len(held_out)
    write_json(metrics, out_dir / "metrics.json")
    (scratch_dir / CHECKPOINT_NAME).unlink(missing_ok=True)
    return metrics

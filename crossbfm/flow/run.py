"""Train, evaluate and write the latent generator: what the flow stage's unit does.

Files written to ``out_dir``:

* ``flow.safetensors``: weights + configuration (:func:`crossbfm.flow.load_flow`);
* ``curves.mcap``: channel ``/flow/train`` (epoch, mean training loss, held-out loss where there
  are held-out clips); log time = epoch x 1 s;
* ``metrics.json``: parameters, budget, final losses and the held-out distribution checks
  (:mod:`crossbfm.flow.evaluate`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from crossbfm.datasets.mcap_io import Field, McapWriter, MessageType
from crossbfm.encoder.model import parameter_count
from crossbfm.encoder.run import write_json
from crossbfm.flow.checkpoint import save_flow
from crossbfm.flow.dataset import FlowCorpus
from crossbfm.flow.evaluate import evaluate_generator
from crossbfm.flow.model import FlowConfig
from crossbfm.flow.train import CHECKPOINT_NAME, FlowTrainConfig, train_flow

FLOW_FILE = "flow.safetensors"
TRAIN_EPOCH = MessageType(
    "crossbfm.FlowTrainEpoch",
    (
        Field("epoch", "int64"),
        Field("train_loss", "double", doc="mean flow-matching loss (MSE per latent dimension) of the epoch's steps"),
        Field(
            "held_out_loss",
            "double",
            doc="flow loss on fixed held-out chunks, every condition given (NaN without held-out clips)",
        ),
    ),
    doc="One epoch (steps_per_epoch optimisation steps) of the latent generator.",
)
EPOCH_NS = 1_000_000_000


def write_curves(history: list[dict[str, Any]], path: Path) -> None:
    """The training curve as MCAP, one message per epoch."""
    with McapWriter(path) as out:
        out.add_channel("/flow/train", TRAIN_EPOCH)
        for record in history:
            message = {
                "epoch": record["epoch"],
                "train_loss": record["train_loss"],
                "held_out_loss": record.get("held_out_loss", math.nan),
            }
            out.write("/flow/train", record["epoch"] * EPOCH_NS, message)


def run_flow(
    corpus: FlowCorpus,
    model_config: FlowConfig,
    config: FlowTrainConfig,
    *,
    scratch_dir: Path,
    out_dir: Path,
    eval_frames: int,
    sample_steps: int,
    guidance: float,
    progress: bool = False,
) -> dict[str, Any]:
    """Train (resuming from ``scratch_dir``), write the files, return the metrics; the checkpoint is then deleted."""
    result = train_flow(corpus, model_config, config, scratch_dir, progress=progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_flow(result.model, out_dir / FLOW_FILE)
    write_curves(result.history, out_dir / "curves.mcap")
    evaluation = evaluate_generator(
        result.model, corpus, frames=eval_frames, steps=sample_steps, guidance=guidance, seed=config.seed
    )
    last = result.history[-1]
    metrics: dict[str, Any] = {
        "modes": list(model_config.modes),
        "parameters": parameter_count(result.model),
        "width": model_config.width,
        "layers": model_config.layers,
        "epochs": config.epochs,
        "steps": config.epochs * config.steps_per_epoch,
        "batch_chunks": result.batch_chunks,
        "train_chunks_seen": config.epochs * config.steps_per_epoch * result.batch_chunks,
        "train_loss": last["train_loss"],
        **({"held_out_loss": last["held_out_loss"]} if "held_out_loss" in last else {}),
        "evaluation": evaluation,
    }
    write_json(metrics, out_dir / "metrics.json")
    (scratch_dir / CHECKPOINT_NAME).unlink(missing_ok=True)
    return metrics

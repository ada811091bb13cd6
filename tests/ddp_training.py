"""Train the encoder or the flow model on a synthetic corpus, alone or under ``torchrun``
(tests/test_distributed_training.py).

    python tests/ddp_training.py encoder RUN_DIR --batch 8 --epochs 4
    torchrun --nproc-per-node 2 tests/ddp_training.py flow RUN_DIR --batch 4 --epochs 4

``--batch`` is per process (windows for the encoder, chunks for flow). The main rank writes
``RUN_DIR/history.json``: the epochs this invocation trained (after a resume), their training
losses and, for flow, the held-out losses.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch


def train_encoder_run(run_dir: Path, batch: int, epochs: int) -> tuple[int, list[dict]]:
    from crossbfm.encoder import EncoderConfig, TrainConfig, train_encoder
    from crossbfm.encoder.synthetic import synthetic_corpus

    corpus = synthetic_corpus(train_clips=6, validation_clips=1, frames=200, seed=3)
    config = TrainConfig(
        epochs=epochs, batch_windows=batch, window_frames=32, context_frames=32,
        learning_rate=3e-3, validate_every_epochs=1000, device="cpu",
    )  # fmt: skip
    result = train_encoder(
        corpus, EncoderConfig(hidden=32, layers=1, heads=4), config, run_dir,
        train_robots=corpus.robots, eval_robots=corpus.robots[:1],
    )  # fmt: skip
    return result.resumed_from_epoch, result.history


def train_flow_run(run_dir: Path, batch: int, epochs: int) -> tuple[int, list[dict]]:
    from flow_stages import LATENTS, MOTION, TRAIN, VALIDATION

    from crossbfm.flow.dataset import FlowCorpus
    from crossbfm.flow.model import FlowConfig
    from crossbfm.flow.train import FlowTrainConfig, train_flow

    corpus = FlowCorpus(LATENTS, MOTION, TRAIN, VALIDATION)
    model = FlowConfig(modes=corpus.modes, width=32, layers=1, heads=4, chunk_frames=16, history_frames=4, time_dim=16)
    config = FlowTrainConfig(
        epochs=epochs, steps_per_epoch=3, batch_chunks=batch, held_out_chunks=4, learning_rate=3e-3, device="cpu"
    )
    result = train_flow(corpus, model, config, run_dir)
    return result.resumed_from_epoch, result.history


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("model", choices=("encoder", "flow"))
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--batch", type=int, required=True)
    parser.add_argument("--epochs", type=int, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    train = train_encoder_run if args.model == "encoder" else train_flow_run
    resumed_from, history = train(args.run_dir, args.batch, args.epochs)
    if int(os.environ.get("RANK", "0")) == 0:
        trained = history[resumed_from:]
        record = {
            "resumed_from": resumed_from,
            "losses": [r["train_loss"] for r in trained],
            "held_out": [r["held_out_loss"] for r in trained if "held_out_loss" in r],
        }
        (args.run_dir / "history.json").write_text(json.dumps(record))


if __name__ == "__main__":
    main()

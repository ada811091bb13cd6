"""Train the encoder on the synthetic corpus, alone or under ``torchrun`` (tests/test_distributed_training.py).

    python tests/ddp_encoder_training.py RUN_DIR --batch-windows 8 --epochs 4
    torchrun --nproc-per-node 2 tests/ddp_encoder_training.py RUN_DIR --batch-windows 4 --epochs 4

The main rank writes ``RUN_DIR/history.json`` (the epochs this invocation trained, after a resume).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

from crossbfm.encoder import EncoderConfig, TrainConfig, train_encoder
from crossbfm.encoder.synthetic import synthetic_corpus


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--batch-windows", type=int, required=True)
    parser.add_argument("--epochs", type=int, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    corpus = synthetic_corpus(train_clips=6, validation_clips=1, frames=200, seed=3)
    config = TrainConfig(
        epochs=args.epochs, batch_windows=args.batch_windows, window_frames=32, context_frames=32,
        learning_rate=3e-3, validate_every_epochs=1000, device="cpu",
    )  # fmt: skip
    result = train_encoder(
        corpus, EncoderConfig(hidden=32, layers=1, heads=4), config, args.run_dir,
        train_robots=corpus.robots, eval_robots=corpus.robots[:1],
    )  # fmt: skip
    if int(os.environ.get("RANK", "0")) == 0:
        trained = [r["train_loss"] for r in result.history[result.resumed_from_epoch :]]
        (args.run_dir / "history.json").write_text(
            json.dumps({"resumed_from": result.resumed_from_epoch, "losses": trained})
        )


if __name__ == "__main__":
    main()

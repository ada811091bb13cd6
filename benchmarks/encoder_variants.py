"""Encoder-variant cost: what each variant of the stage costs against the unified encoder.

    python benchmarks/encoder_variants.py [--steps 4] [--epochs 20] [--json FILE]

Measures the optimisation-step time of each variant's shape (batch 22 windows x its training
robots x 64 frames; synthetic corpus) in one run, and projects the training time of the embedded
default (3 robots; 180 windows per epoch, so 9 steps per epoch) at ``--epochs``: unified and
bidirectional H = 256 x 3 robots, per-robot encoders (1 robot each, three of them) at H = 256 and
at the paper's H = 512, leave-one-robot-out (2 robots), data-scaling fractions at the unified
step count (``fraction_budget = "steps"``). Validation passes are not counted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from encoder import training_step_s  # noqa: E402  (the sibling benchmark's step timer)

from crossbfm.encoder import EncoderConfig, parameter_count  # noqa: E402
from crossbfm.encoder.model import CrossEmbodimentEncoder  # noqa: E402
from crossbfm.encoder.train import resolve_device  # noqa: E402

DEFAULT_ROBOTS = 3
DEFAULT_WINDOWS_PER_EPOCH = 180
BATCH_WINDOWS = 22


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    device = resolve_device("auto")
    steps = args.epochs * math.ceil(DEFAULT_WINDOWS_PER_EPOCH / BATCH_WINDOWS)
    shapes = {  # variant: (training robots, hidden, how many such encoders the variant set trains)
        "unified (H 256, 3 robots)": (DEFAULT_ROBOTS, 256, 1),
        "per-robot H 256 (x3)": (1, 256, DEFAULT_ROBOTS),
        "per-robot H 512 (x3)": (1, 512, DEFAULT_ROBOTS),
        "leave-one-robot-out (x3)": (DEFAULT_ROBOTS - 1, 256, DEFAULT_ROBOTS),
    }
    figures: dict[str, dict[str, float]] = {}
    for name, (robots, hidden, count) in shapes.items():
        config = EncoderConfig(hidden=hidden)
        step_s = training_step_s(robots, args.steps, device, config)
        figures[name] = {
            "robots": robots,
            "hidden": hidden,
            "encoders": count,
            "parameters": parameter_count(CrossEmbodimentEncoder(config)),
            "step_s": step_s,
            "steps": steps,
            "train_s": count * steps * step_s,
        }
    unified = figures["unified (H 256, 3 robots)"]["train_s"]
    table = Table(title=f"encoder variants on {device}: {args.epochs} epochs of the embedded default = {steps} steps")
    for column in ("variant", "parameters", "step s", "train s (all encoders)", "vs unified"):
        table.add_column(column)
    for name, f in figures.items():
        f["vs_unified"] = f["train_s"] / unified
        table.add_row(
            name, f"{f['parameters']:,}", f"{f['step_s']:.3f}", f"{f['train_s']:.0f}", f"{f['vs_unified']:.2f}"
        )
    wide, narrow = figures["per-robot H 512 (x3)"], figures["per-robot H 256 (x3)"]
    table.add_row("per-robot H 512 / H 256", "", f"{wide['step_s'] / narrow['step_s']:.2f}", "", "")
    Console().print(table)
    if args.json is not None:
        args.json.write_text(json.dumps({"device": str(device), "variants": figures}, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()

"""Encoder benchmark: training throughput, model FLOPs utilisation, streaming latency, paper budget, context.

    python benchmarks/encoder.py [--robots 3] [--steps 6] [--workspace WS [--epochs 20]] [--stream-workspace WS]
        [--stream-only] [--baseline CHECKOUT] [--json FILE]

* training throughput: optimisation steps of the paper's batch (22 windows x R robots x 64 frames,
  H = 256) on the synthetic corpus, reported as windows/s (window indices) and robot-windows/s;
* MFU: the model FLOPs of those steps per second (analytic count: 2 FLOPs per multiply-add of every
  matmul, attention scores and mixing over the full window, backward = 2 x forward) against the
  machine's own measured fp32 matmul FLOP/s on the same device and threads, both timed with
  :func:`_common.clock_s` (CPU seconds of the process on the CPU, so rates are per CPU second);
* streaming latency per frame on one CPU core (issue 18 target < 0.5 ms where the fp32 torch step
  took 1.1 ms: at most 0.45 x the torch step), one stream and R streams at once, for the sliding
  rotary encoder (after) and the restarting absolute one (before), each with the torch kernel and
  the fast one (``StreamingEncoder(fast=True)``, one compiled numba call) with fp32 and with int8
  weights, in one run and alternating, timed in CPU time of the stepping thread (robust to other
  load on a shared machine); with ``--baseline CHECKOUT`` (the code the issue was filed against)
  also that checkout's streaming step, in a subprocess of the same run;
* with ``--stream-workspace`` (a workspace built by ``pipeline run --until encoder``): its unified
  encoder streamed over the validation clips with every kernel: alignment of each and the
  per-frame cosine of each fast precision to torch (target: |alignment difference| <= 0.001);
* with ``--workspace`` (a workspace built by ``pipeline run --until label`` on the embedded
  default): the unified encoder trained ``--epochs`` epochs (the stage's defaults otherwise) with
  absolute positions and restarting context (before) and with rotary positions and a sliding
  window (after), on the same corpus in one run: validation alignment and the cosine to z* by
  position in the 64-frame window (the restarting encoder's chunk start is position 0);
* the paper's 400-epoch budget on LAFAN1 (496,672 frames, one epoch = 7,760 windows x R robots)
  at the measured step time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from crossbfm.distributed import DataParallel
from crossbfm.encoder import CrossEmbodimentEncoder, EncoderConfig, MultiRobotWindowDataset, StreamingEncoder
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.encoder.train import TrainConfig, resolve_device, train_epoch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import clock_s, figure_table, matmul_flops_per_s, mfu_row, step_ms, write_figures  # noqa: E402

LAFAN_FRAMES = 496_672
PAPER_EPOCHS = 400
STREAM_TARGET_MS = 0.5
ISSUE_FP32_MS = 1.1
"""Issue 18's fp32 streaming step on a calm 2-core machine; the target is the ratio to it here."""
STREAM_TARGET_RATIO = STREAM_TARGET_MS / ISSUE_FP32_MS


def forward_flops_per_window(config: EncoderConfig, frames: int) -> float:
    """Forward FLOPs of one window of ``frames`` frames."""
    h = config.hidden
    matmul = config.input_dim * h + config.layers * (4 * h * h + 2 * config.ff_multiplier * h * h)
    matmul += h * config.latent_dim
    attention = config.layers * 2 * frames * h  # q.k scores and weighted values, per frame
    return 2.0 * frames * (matmul + attention)


def training_step_s(robots: int, steps: int, device: torch.device, model_config: EncoderConfig | None = None) -> float:
    """Seconds per optimisation step of 22 windows x ``robots`` robots (default model: H = 256)."""
    config = TrainConfig(device=device.type)
    corpus = synthetic_corpus(
        [f"robot{i}" for i in range(robots)], train_clips=4, validation_clips=0, frames=64 * 22 * (steps + 2) // 2
    )
    torch.manual_seed(0)
    model = CrossEmbodimentEncoder(model_config or EncoderConfig()).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    data = MultiRobotWindowDataset(corpus, corpus.robots, corpus.full_spans(), window_frames=64, seed=0)
    batches = [b for b in data.batches(0, config.batch_windows) if len(b.features) == 22 * robots][: steps + 1]
    alone = DataParallel(device=device)  # one process, no process group
    train_epoch(model, optimizer, batches[:1], config, alone, robots)  # warm-up
    start = clock_s(device)
    train_epoch(model, optimizer, batches[1:], config, alone, robots)
    return (clock_s(device) - start) / len(batches[1:])


STREAM_KERNELS = {"torch": {}, "fast fp32": {"fast": True, "weights": "fp32"}, "fast int8": {"fast": True}}
"""The streaming kernels the benchmark compares: name -> :class:`StreamingEncoder` options."""


def streaming_ms(streams: int, positions: str = "rotary", frames: int = 512, rounds: int = 4) -> dict[str, dict]:
    """Median and 90th-percentile CPU milliseconds per step on one thread, for every kernel.

    The kernels step in alternating rounds of ``frames`` frames after a full cache, so a change of
    load on the machine falls on all; each fast kernel's ``ratio`` is its median / torch's.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = CrossEmbodimentEncoder(EncoderConfig(positions=positions))
    x = np.random.default_rng(0).normal(size=(frames + 64, streams, 163)).astype(np.float32)
    encoders = {
        name: StreamingEncoder(model, context_frames=64, streams=streams, **options)
        for name, options in STREAM_KERNELS.items()
    }
    out = step_ms(encoders, x, 64, rounds)
    torch.set_num_threads(threads)
    for name in encoders:
        out[name]["ratio"] = out[name]["ms"] / out["torch"]["ms"]
    return out


BASELINE_STEP = """
import json, sys
import numpy as np, torch
from crossbfm.encoder import CrossEmbodimentEncoder, EncoderConfig, StreamingEncoder
frames, rounds = int(sys.argv[1]), int(sys.argv[2])
sys.path.insert(0, sys.argv[3])
from _common import step_ms
torch.set_num_threads(1)
torch.manual_seed(0)
encoder = StreamingEncoder(CrossEmbodimentEncoder(EncoderConfig()), context_frames=64)
x = np.random.default_rng(0).normal(size=(frames + 64, 1, 163)).astype(np.float32)
print(json.dumps(step_ms({"baseline": encoder}, x, 64, rounds)["baseline"]))
"""
"""The streaming step of another checkout (its default encoder, one stream, context 64), timed as
:func:`streaming_ms` times it (:func:`_common.step_ms`); only the API every version has."""


def baseline_streaming_ms(checkout: Path, frames: int = 512, rounds: int = 2) -> dict[str, float]:
    """CPU ms per step of ``checkout``'s own :class:`StreamingEncoder` (torch, one thread), in a subprocess."""
    env = dict(os.environ, PYTHONPATH=str(checkout.resolve()), OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-c", BASELINE_STEP, str(frames), str(rounds), str(Path(__file__).resolve().parent)],
        env=env,
        capture_output=True,
        text=True,
    )
    if result.returncode:
        raise SystemExit(f"baseline checkout {checkout}: its streaming step failed:\n{result.stderr}")
    return {"checkout": str(checkout), **json.loads(result.stdout.strip().splitlines()[-1])}


def fast_stream_alignment(workspace: Path) -> dict:
    """The workspace's unified encoder streamed over its validation clips by every kernel."""
    from crossbfm.encoder.checkpoint import load_encoder
    from crossbfm.pipeline.stage import StageContext
    from crossbfm.pipeline.store import Store
    from crossbfm.stages.encoder import EncoderParams, load_corpus

    inputs = latest_entries(Store(workspace), ("ingest", "align", "label", "encoder"))
    encoder_entry = inputs["encoder"]
    model = load_encoder(encoder_entry.unit_dir("unified") / "encoder.safetensors")
    robots = sorted({n.rpartition("__")[2] for n in inputs["align"].unit_names})
    corpus, _ = load_corpus(StageContext(params=EncoderParams(), inputs=inputs, workspace=workspace), robots)
    return stream_kernels_on_validation(model, corpus, robots, int(encoder_entry.params["context_frames"]))


def stream_kernels_on_validation(model, corpus, robots: list[str], context_frames: int) -> dict[str, dict]:
    """Every validation clip streamed (all robots at once) by every kernel, one thread: each one's
    alignment (mean cosine to z*) and each fast kernel's per-frame cosine to the torch kernel."""
    from crossbfm.encoder.metrics import row_cosines

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    latents: dict[str, list[np.ndarray]] = {name: [] for name in STREAM_KERNELS}
    labels = []
    for clip in corpus.validation_clips:
        streams = np.stack([corpus.features[robot][clip] for robot in robots], axis=1)  # (T, robots, 163)
        for name, options in STREAM_KERNELS.items():
            encoder = StreamingEncoder(model, context_frames=context_frames, streams=len(robots), **options)
            latents[name].append(np.concatenate([encoder.step(frame) for frame in streams]))  # (T * robots, 256)
        labels.append(np.repeat(corpus.labels[clip], len(robots), axis=0))
    torch.set_num_threads(threads)
    targets = np.concatenate(labels)
    by_kernel = {name: np.concatenate(parts) for name, parts in latents.items()}
    reference = by_kernel["torch"]
    out: dict[str, dict] = {}
    for name, kernel_latents in by_kernel.items():
        between = row_cosines(kernel_latents, reference)
        out[name] = {
            "alignment": float(np.mean(row_cosines(kernel_latents, targets))),
            "cosine_to_torch_mean": float(np.mean(between)),
            "cosine_to_torch_min": float(np.min(between)),
            "max_abs_difference": float(np.abs(kernel_latents - reference).max()),
        }
        out[name]["alignment_difference"] = out[name]["alignment"] - out["torch"]["alignment"]
    return {"frames": len(targets) // len(robots), "robots": len(robots), "kernels": out}


def latest_entries(store, stages: tuple[str, ...]) -> dict:
    """The entries each stage built last, checked to be built on one another (any code version)."""
    records = {name: store.read_latest(name) for name in stages}
    missing = [name for name, record in records.items() if record is None]
    if missing:
        raise SystemExit(f"{store.workspace}: stages {missing} are not built; run pipeline run --until label")
    for name, record in records.items():
        for upstream, key in record["components"]["inputs"].items():
            if upstream in records and records[upstream]["key"] != key:
                raise SystemExit(
                    f"{store.workspace}: the last {name} was built on another {upstream}; rerun the pipeline"
                )
    return {name: store.read_entry(name, record["key"]) for name, record in records.items()}


def context_comparison(workspace: Path, epochs: int) -> dict[str, dict]:
    """Before (absolute, restarting) and after (rotary, sliding) on a built default workspace."""
    from crossbfm.determinism import DeterministicTorch
    from crossbfm.encoder.metrics import cosine_by_window_position, latent_metrics, predict_clips, summarise
    from crossbfm.encoder.train import train_encoder
    from crossbfm.pipeline.stage import StageContext
    from crossbfm.pipeline.store import Store
    from crossbfm.stages.encoder import EncoderParams, encoder_configs, load_corpus

    inputs = latest_entries(Store(workspace), ("ingest", "align", "label"))
    params = EncoderParams(epochs=epochs, validate_every_epochs=epochs)
    robots = sorted({n.rpartition("__")[2] for n in inputs["align"].unit_names})
    corpus, _ = load_corpus(StageContext(params=params, inputs=inputs, workspace=workspace), robots)
    base, train_config = encoder_configs(params)
    clips = corpus.validation_clips
    labels = np.concatenate([corpus.labels[c] for c in clips])
    lengths = [corpus.clip_frames(c) for c in clips]
    out = {}
    for name, positions in (("before", "absolute"), ("after", "rotary")):
        config = dataclasses.replace(base, positions=positions)
        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as run_dir, DeterministicTorch(params.threads):
            model = train_encoder(
                corpus, config, train_config, Path(run_dir), train_robots=robots, eval_robots=robots, progress=True
            ).model
            predictions = predict_clips(model, corpus, clips, robots, context_frames=params.context_frames)
        by_position = np.mean(
            [cosine_by_window_position(predictions[r], labels, lengths, params.context_frames) for r in robots], axis=0
        )
        out[name] = {
            "positions": positions,
            "train_s": time.perf_counter() - start,
            **summarise(latent_metrics(predictions, labels, seed=params.seed)),
            "cosine_by_position": by_position.tolist(),
        }
    return out


def print_context(context: dict[str, dict], epochs: int) -> None:
    table = figure_table(
        f"context on the embedded default (unified encoder, {epochs} epochs each, validation clips)",
        ("measure", "before: absolute, restarting", "after: rotary, sliding", "after - before"),
    )
    before, after = context["before"], context["after"]
    rows = [
        ("validation alignment", before["alignment_mean"], after["alignment_mean"]),
        ("cross-robot agreement", before["agreement_mean"], after["agreement_mean"]),
        ("cosine at window position 0", before["cosine_by_position"][0], after["cosine_by_position"][0]),
        (
            "cosine, positions 1-63 (mean)",
            np.mean(before["cosine_by_position"][1:]),
            np.mean(after["cosine_by_position"][1:]),
        ),
        ("cosine, lowest position", min(before["cosine_by_position"]), min(after["cosine_by_position"])),
    ]
    for name, b, a in rows:
        table.add_row(name, f"{b:.4f}", f"{a:.4f}", f"{a - b:+.4f}")
    Console().print(table)
    cells = " ".join(
        f"{i}:{b:.2f}/{a:.2f}"
        for i, (b, a) in enumerate(zip(before["cosine_by_position"], after["cosine_by_position"], strict=True))
        if i < 4 or i % 16 == 15
    )
    Console().print(f"cosine by position, before/after: {cells}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--workspace", type=Path, default=None, help="built default workspace: context before/after")
    parser.add_argument("--epochs", type=int, default=20, help="training epochs of each encoder with --workspace")
    parser.add_argument(
        "--stream-workspace", type=Path, default=None, help="workspace built until encoder: fast vs torch stream"
    )
    parser.add_argument("--stream-only", action="store_true", help="streaming figures only (no training steps)")
    parser.add_argument(
        "--baseline", type=Path, default=None, help="a checkout of the code before: its streaming step in the same run"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    device = resolve_device("auto")
    figures: dict[str, object] = {
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "robots": args.robots,
    }
    if not args.stream_only:
        table = figure_table(
            f"encoder (H=256, batch 22 windows x {args.robots} robots x 64 frames) on {device}",
            ("measure", "value", "peer / target", "ratio"),
        )
        peak = matmul_flops_per_s(device)
        step_s = training_step_s(args.robots, args.steps, device)
        achieved = 3.0 * forward_flops_per_window(EncoderConfig(), 64) * 22 * args.robots / step_s
        steps_per_epoch = math.ceil(LAFAN_FRAMES // 64 / 22)
        paper_h = PAPER_EPOCHS * steps_per_epoch * step_s / 3600
        figures |= {
            "train_step_s": step_s,
            "train_windows_per_s": 22 / step_s,
            "train_robot_windows_per_s": 22 * args.robots / step_s,
            "model_flops_per_s": achieved,
            "matmul_flops_per_s": peak,
            "mfu": achieved / peak,
            "paper_budget_steps": PAPER_EPOCHS * steps_per_epoch,
            "paper_budget_hours": paper_h,
        }
        table.add_row(
            "train windows/s (per CPU s on CPU)",
            f"{22 / step_s:.1f}",
            f"robot-windows/s {22 * args.robots / step_s:.1f}",
            "",
        )
        table.add_row(*mfu_row(achieved, peak))
        table.add_row("paper 400 epochs LAFAN1", f"{paper_h:.1f} h", f"{PAPER_EPOCHS * steps_per_epoch} steps", "")
        Console().print(table)
    streams = {
        "stream_1_stream": streaming_ms(1),
        f"stream_{args.robots}_streams": streaming_ms(args.robots),
        "stream_1_stream_absolute_restarting": streaming_ms(1, "absolute"),
    }
    figures |= streams
    baseline = baseline_streaming_ms(args.baseline) if args.baseline is not None else None
    figures["stream_1_stream_baseline"] = baseline
    stream_table = figure_table(
        f"streaming, CPU ms/step on 1 core (target <= {STREAM_TARGET_RATIO:.2f} x the fp32 torch step: "
        f"{STREAM_TARGET_MS} ms where it took {ISSUE_FP32_MS} ms)",
        ("context, streams", "kernel", "ms/step (p90)", "/ torch", "/ baseline torch"),
    )
    for stream, name in zip(
        streams.values(),
        ("rotary sliding, 1", f"rotary sliding, {args.robots} (per step)", "absolute restarting, 1"),
        strict=True,
    ):
        for kernel, figure in stream.items():
            stream_table.add_row(
                name,
                kernel,
                f"{figure['ms']:.3f} ({figure['ms_p90']:.3f})",
                f"{figure['ratio']:.2f}",
                f"{figure['ms'] / baseline['ms']:.2f}" if baseline is not None and name.endswith(", 1") else "",
            )
    if baseline is not None:
        stream_table.add_row(
            "absolute restarting, 1",
            f"baseline torch ({args.baseline})",
            f"{baseline['ms']:.3f} ({baseline['ms_p90']:.3f})",
        )
    Console().print(stream_table)
    if args.stream_workspace is not None:
        figures["fast_stream_alignment"] = accuracy = fast_stream_alignment(args.stream_workspace)
        accuracy_table = figure_table(
            f"streamed unified encoder, {accuracy['frames']} validation frames x {accuracy['robots']} robots",
            ("kernel", "alignment", "- torch (target |d| <= 0.001)", "cosine to torch: mean | min", "max |difference|"),
        )
        for kernel, figure in accuracy["kernels"].items():
            accuracy_table.add_row(
                kernel,
                f"{figure['alignment']:.5f}",
                f"{figure['alignment_difference']:+.2e}",
                f"{figure['cosine_to_torch_mean']:.7f} | {figure['cosine_to_torch_min']:.7f}",
                f"{figure['max_abs_difference']:.2e}",
            )
        Console().print(accuracy_table)
    if args.workspace is not None:
        figures["context"] = context_comparison(args.workspace, args.epochs)
        figures["context_epochs"] = args.epochs
        print_context(figures["context"], args.epochs)
    write_figures(args.json, figures)


if __name__ == "__main__":
    main()

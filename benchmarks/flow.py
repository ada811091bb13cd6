"""Flow (latent generator) benchmark: training tokens/s and MFU, sampling latency per 64-frame chunk.

    python benchmarks/flow.py [--preset embedded|paper] [--batch N] [--steps 3] [--json FILE]

* training throughput: optimisation steps of the preset's model on random chunks (tokens = frames
  of the chunks), reported as tokens/s and chunks/s;
* MFU: the model FLOPs of those steps per second (analytic count: 2 FLOPs per multiply-add of every
  matmul, attention scores and mixing, the memory's key/value projections; backward = 2 x forward)
  against the machine's own fp32 matmul FLOP/s measured on the same device and threads
  (:func:`_common.matmul_flops_per_s`). On the CPU
  both are timed in CPU seconds of this process (``time.process_time``), so other jobs on a shared
  machine slow neither side (the wall clock made the MFU swing past 1 at a load average of 20); on
  a GPU both are synchronised wall time;
* the preset's whole training budget (epochs x steps x chunks) in tokens and FLOPs, and its time at
  the measured rate;
* sampling latency of one 64-frame chunk (20 Euler steps, guidance 2.5): classifier-free guidance
  as two forward passes per step against one batched pass of twice the batch, side by side (CPU
  seconds on the CPU).

Figures: see the README's benchmark table (they are measured, with the load average, per run).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from crossbfm.encoder.model import parameter_count
from crossbfm.encoder.train import resolve_device
from crossbfm.flow.dataset import ChunkSampler, FlowCorpus
from crossbfm.flow.model import FlowCondition, FlowConfig, VelocityField
from crossbfm.flow.sampling import sample_chunk
from crossbfm.flow.train import flow_matching_loss, seeded_generator
from crossbfm.stages.flow import PRESETS, FlowParams, flow_configs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import clock_s, figure_table, matmul_flops_per_s, mfu_row, write_figures  # noqa: E402

MODES = ("walk", "run", "jump", "dance")


def forward_flops_per_chunk(config: FlowConfig) -> float:
    """Forward FLOPs of one chunk of ``chunk_frames`` frames with a full memory (mode + history)."""
    w, frames, memory = config.width, config.chunk_frames, 1 + config.history_frames
    per_frame = (config.latent_dim + config.time_dim) * w + config.motion_dim * w + w * config.latent_dim
    per_frame += config.layers * ((3 + 1 + 1 + 1) * w * w + 2 * config.ff_multiplier * w * w)
    per_frame += config.layers * 2 * (frames + memory) * w  # self- and cross-attention scores and mixing
    per_chunk_memory = memory * (config.latent_dim * w + config.layers * 2 * w * w)
    return 2.0 * (frames * per_frame + per_chunk_memory)


def random_corpus(frames: int = 600, clips: int = 4) -> FlowCorpus:
    rng = np.random.default_rng(0)
    latents, motion = {}, {}
    for i in range(clips):
        name = f"{MODES[i % len(MODES)]}{i + 1}_subject1"
        z = rng.normal(size=(frames, 256))
        latents[name] = (16 * z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)
        motion[name] = rng.normal(size=(frames, 163)).astype(np.float32)
    return FlowCorpus(latents, motion, tuple(sorted(latents)), ())


def training_step_s(config: FlowConfig, batch: int, steps: int, device: torch.device) -> float:
    corpus = random_corpus()
    torch.manual_seed(0)
    model = VelocityField(config).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4)
    sampler = ChunkSampler(
        corpus, corpus.train_clips, config.modes, chunk_frames=config.chunk_frames, history_frames=config.history_frames
    )
    batches = [sampler.batch(sampler.draw(np.random.default_rng([0, s]), batch)).to(device) for s in range(steps + 1)]
    times = []
    for s, chunk_batch in enumerate(batches):
        start = clock_s(device)
        loss = flow_matching_loss(model, chunk_batch, seeded_generator(0, s), 0.1)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        times.append(clock_s(device) - start)
    return float(np.median(times[1:]))  # the first step warms up


def sampling_ms(config: FlowConfig, device: torch.device, batched: bool, repeats: int) -> float:
    """Median milliseconds to sample one 64-frame chunk (20 steps, guidance 2.5, mode + history given)."""
    torch.manual_seed(0)
    model = VelocityField(config).to(device).eval()
    condition = FlowCondition(
        mode=torch.zeros(1, dtype=torch.int64, device=device),
        history=torch.randn(1, config.history_frames, 256, device=device),
        history_valid=torch.ones(1, config.history_frames, dtype=torch.bool, device=device),
    )
    noise = torch.randn(1, config.chunk_frames, 256, device=device)
    times = []
    for _ in range(repeats + 1):
        start = clock_s(device)
        sample_chunk(model, noise, condition, steps=20, guidance=2.5, batched=batched)
        times.append(clock_s(device) - start)
    return 1e3 * float(np.median(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="embedded")
    parser.add_argument("--batch", type=int, default=None, help="chunks per step (default: the preset's)")
    parser.add_argument("--steps", type=int, default=3, help="timed training steps (after one warm-up step)")
    parser.add_argument("--sample-repeats", type=int, default=3, help="timed chunks per sampling mode")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    device = resolve_device("auto", "flow")
    config, train = flow_configs(FlowParams(preset=args.preset), MODES)
    batch = args.batch or train.batch_chunks
    peak = matmul_flops_per_s(device)
    step_s = training_step_s(config, batch, args.steps, device)
    tokens_per_s = batch * config.chunk_frames / step_s
    achieved = 3.0 * forward_flops_per_chunk(config) * batch / step_s
    two_pass_ms = sampling_ms(config, device, batched=False, repeats=args.sample_repeats)
    batched_ms = sampling_ms(config, device, batched=True, repeats=args.sample_repeats)
    parameters = parameter_count(VelocityField(config))
    budget_chunks = train.epochs * train.steps_per_epoch * train.batch_chunks
    budget_flops = 3.0 * forward_flops_per_chunk(config) * budget_chunks
    clock = "CPU s" if device.type == "cpu" else "s"
    load = os.getloadavg()[0]
    figures = {
        "device": str(device),
        "clock": clock,
        "load_average_1min": load,
        "torch_threads": torch.get_num_threads(),
        "preset": args.preset,
        "parameters": parameters,
        "batch_chunks": batch,
        "budget_steps": train.epochs * train.steps_per_epoch,
        "budget_tokens": budget_chunks * config.chunk_frames,
        "budget_flops": budget_flops,
        "budget_hours_at_measured_rate": budget_flops / achieved / 3600,
        "train_step_s": step_s,
        "train_tokens_per_s": tokens_per_s,
        "train_chunks_per_s": batch / step_s,
        "model_flops_per_s": achieved,
        "matmul_flops_per_s": peak,
        "mfu": achieved / peak,
        "sample_chunk_ms_two_passes": two_pass_ms,
        "sample_chunk_ms_batched": batched_ms,
        "batched_speedup": two_pass_ms / batched_ms,
    }
    title = (
        f"flow {args.preset} (W={config.width}, {config.layers} layers, {parameters / 1e6:.2f} M parameters; "
        f"batch {batch} x {config.chunk_frames} frames) on {device}, {torch.get_num_threads()} threads; "
        f"times in {clock}, load average {load:.1f}"
    )
    table = figure_table(title, ("measure", "value", "peer", "ratio"))
    table.add_row("train tokens/s", f"{tokens_per_s:,.0f}", f"chunks/s {batch / step_s:.2f}", "")
    table.add_row(*mfu_row(achieved, peak))
    table.add_row(
        "sample 1 chunk, 20 steps, CFG 2.5",
        f"batched {batched_ms:.1f} ms",
        f"two passes {two_pass_ms:.1f} ms",
        f"{two_pass_ms / batched_ms:.2f}x",
    )
    table.add_row(
        f"{args.preset} budget ({train.epochs * train.steps_per_epoch:,} steps x {train.batch_chunks} chunks)",
        f"{budget_flops / 1e12:,.4g} TFLOP",
        f"{budget_chunks * config.chunk_frames / 1e6:,.4g} M tokens",
        f"{budget_flops / achieved / 3600:,.3g} h at this rate",
    )
    Console().print(table)
    write_figures(args.json, figures)


if __name__ == "__main__":
    main()

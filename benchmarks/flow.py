"""Flow (latent generator) benchmark: training tokens/s and MFU, sampling latency per 64-frame chunk.

    python benchmarks/flow.py [--preset embedded|paper] [--batch N] [--steps 3] [--json FILE]

* training throughput: optimisation steps of the preset's model on random chunks (tokens = frames
  of the chunks), reported as tokens/s and chunks/s;
* MFU: the model FLOPs of those steps per second (analytic count: 2 FLOPs per multiply-add of every
  matmul, attention scores and mixing, the memory's key/value projections; backward = 2 x forward)
  against the machine's own measured fp32 matmul FLOP/s on the same device and threads (the
  encoder benchmark's measurement, :func:`_common.matmul_flops_per_s`);
* sampling latency of one 64-frame chunk (20 Euler steps, guidance 2.5): classifier-free guidance
  as two forward passes per step against one batched pass of twice the batch, side by side.

Measured on this project's 2-core CPU machine, 1 thread, under a load average of about 20 (other
jobs; the figures are noisy, and an MFU above 1 shows the matmul peak was measured at a worse
moment than the steps): embedded (W=256, 2 layers, 1.84 M parameters, batch 16) 1,032 train
tokens/s, MFU 0.91, one chunk 1.39 s batched vs 1.69 s in two passes (1.21x); paper (W=512,
6 layers, 19.45 M parameters, batch 8) 249 tokens/s, MFU 1.50, one chunk 16.6 s batched vs 16.3 s
in two passes (0.98x). No GPU figure: no GPU was available to this work.
"""

from __future__ import annotations

import argparse
import sys
import time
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
from _common import figure_table, matmul_flops_per_s, mfu_row, sync, write_figures  # noqa: E402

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
        sync(device)
        start = time.perf_counter()
        loss = flow_matching_loss(model, chunk_batch, seeded_generator(0, s), 0.1)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        sync(device)
        times.append(time.perf_counter() - start)
    return float(np.median(times[1:]))  # the first step warms up


def sampling_ms(config: FlowConfig, device: torch.device, batched: bool, repeats: int = 3) -> float:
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
        sync(device)
        start = time.perf_counter()
        sample_chunk(model, noise, condition, steps=20, guidance=2.5, batched=batched)
        sync(device)
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="embedded")
    parser.add_argument("--batch", type=int, default=None, help="chunks per step (default: the preset's)")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    device = resolve_device("auto", "flow")
    config, train = flow_configs(FlowParams(preset=args.preset), MODES)
    batch = args.batch or train.batch_chunks
    peak = matmul_flops_per_s(device)
    step_s = training_step_s(config, batch, args.steps, device)
    tokens_per_s = batch * config.chunk_frames / step_s
    achieved = 3.0 * forward_flops_per_chunk(config) * batch / step_s
    two_pass_ms = sampling_ms(config, device, batched=False)
    batched_ms = sampling_ms(config, device, batched=True)
    parameters = parameter_count(VelocityField(config))
    figures = {
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "preset": args.preset,
        "parameters": parameters,
        "batch_chunks": batch,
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
        f"batch {batch} x {config.chunk_frames} frames) on {device}, {torch.get_num_threads()} threads"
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
    Console().print(table)
    write_figures(args.json, figures)


if __name__ == "__main__":
    main()

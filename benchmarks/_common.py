"""What the benchmarks share: the machine's measured matmul peak (the MFU denominator), the clock
it and the training steps are timed with, the command-line options and ending of the env benchmarks (``tracker.py``,
``evaluate.py``), a result table and the ``--json`` file.

Not a benchmark itself; the scripts import it from their own folder (they are not a package).
Heavy libraries (torch, rich) are imported where used, so importing this module costs nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


def clock_s(device) -> float:
    """The benchmarks' clock on ``device`` (a ``torch.device``): CPU seconds of this process on the
    CPU, so other jobs on a shared machine slow neither a measurement nor its peak; on a GPU, wall
    seconds after the queued kernels finish."""
    if device.type == "cuda":
        import torch

        torch.cuda.synchronize()
        return time.perf_counter()
    return time.process_time()


def step_ms(encoders: Mapping[str, Any], frames, warm_frames: int, rounds: int) -> dict[str, dict[str, float]]:
    """Median and 90th-percentile CPU milliseconds (of the calling thread) per ``step`` of each
    streaming encoder over ``frames``: in alternating rounds, each encoder is reset, steps
    ``warm_frames`` untimed (a full cache), then the rest timed, so a change of load falls on all."""
    import numpy as np

    times: dict[str, list[float]] = {name: [] for name in encoders}
    for _ in range(rounds):
        for name, encoder in encoders.items():
            encoder.reset()
            for frame in frames[:warm_frames]:
                encoder.step(frame)
            for frame in frames[warm_frames:]:
                start = time.thread_time()
                encoder.step(frame)
                times[name].append(time.thread_time() - start)
    return {
        name: {"ms": 1e3 * float(np.median(t)), "ms_p90": 1e3 * float(np.percentile(t, 90))}
        for name, t in times.items()
    }


def matmul_flops_per_s(device, size: int = 2048, repeats: int = 8) -> float:
    """fp32 FLOP/s of ``size`` x ``size`` matmuls on ``device`` with torch's current threads (per
    CPU second on the CPU): the peak the benchmarks' model-FLOPs utilisation (MFU) is measured against."""
    import torch

    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    for _ in range(2):
        a @ b
    start = clock_s(device)
    for _ in range(repeats):
        a @ b
    return repeats * 2.0 * size**3 / (clock_s(device) - start)


def mfu_row(achieved_flops_per_s: float, peak_flops_per_s: float) -> tuple[str, str, str, str]:
    """The table row of a training step's model FLOP/s beside the matmul peak, and their ratio (MFU)."""
    return (
        "model FLOP/s (train)",
        f"{achieved_flops_per_s / 1e9:.1f} G",
        f"matmul {peak_flops_per_s / 1e9:.1f} G",
        f"MFU {achieved_flops_per_s / peak_flops_per_s:.2f}",
    )


def add_env_arguments(parser: argparse.ArgumentParser, duration_s: float) -> None:
    """The options the env benchmarks share: device and threads, warp's kernel cache, the
    pipeline workspace of their inputs, its synthetic corpus length [s] and ``--json``."""
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch / OpenMP threads on CPU")
    parser.add_argument("--warp-cache", type=Path, default=None)
    parser.add_argument("--workspace", type=Path, default=None, help="pipeline workspace to keep (default: a temp dir)")
    parser.add_argument("--duration-s", type=float, default=duration_s, help="synthetic motion of the corpus [s]")
    parser.add_argument("--json", type=Path, default=None, help="also write every figure to this file")


def figure_table(title: str, columns: Sequence[str]):
    """A rich table with these column headings."""
    from rich.table import Table

    result = Table(title=title)
    for column in columns:
        result.add_column(column)
    return result


def write_figures(path: Path | None, figures: Mapping[str, Any]) -> None:
    """``figures`` as sorted, indented JSON at ``path`` (nothing when ``path`` is ``None``)."""
    if path is not None:
        path.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n")


def finish(figures: dict[str, Any], started: float, print_table: Callable[[dict], None], json_path: Path | None) -> int:
    """End an env benchmark: the wall time since ``started`` (``time.perf_counter()``) added to
    ``figures``, the table printed, the figures written to ``json_path``; the exit status 0."""
    figures["wall_s"] = time.perf_counter() - started
    print_table(figures)
    write_figures(json_path, figures)
    return 0

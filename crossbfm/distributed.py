"""Data-parallel training with ``torch.distributed``, one code path for one process and many.

Launched by ``torchrun`` (which sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` /
``MASTER_PORT``), :func:`data_parallel` joins the process group, with the gloo backend on CPU and
NCCL on GPUs (one GPU per process, ``cuda:LOCAL_RANK``). Without torchrun it is a world of one and
nothing is initialised, so single-process training is the same code with every collective a no-op.

Semantics a trainer gets from :class:`DataParallel`:

* each rank takes its contiguous share (:meth:`DataParallel.share`) of a *global* batch of
  ``world_size x per-rank`` items, drawn in the order a single process would draw them;
* :meth:`DataParallel.global_mean_loss` turns a rank's summed per-item losses into its part of the
  global mean, so that the gradients DDP averages over ranks are the gradients of the mean over
  the whole global batch: 2 ranks with batch B follow 1 process with batch 2B (to float rounding);
* only the main rank writes files (:attr:`DataParallel.is_main`), the others wait at
  :meth:`DataParallel.barrier`; checkpoints hold the unwrapped model, so they resume under any
  world size.

For a fixed world size the run is deterministic: the same seed on every rank, DDP broadcasting
rank 0's initial weights, fixed shares and a fixed reduction order.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from crossbfm.errors import ConfigError


@dataclass(frozen=True)
class DataParallel:
    """This process's place in a data-parallel run (``world_size == 1``: training alone)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def share(self, items: int) -> slice:
        """This rank's contiguous part of ``items`` global-batch items (``numpy.array_split`` sizes)."""
        base, extra = divmod(items, self.world_size)
        start = self.rank * base + min(self.rank, extra)
        return slice(start, start + base + (self.rank < extra))

    def all_sum(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over every rank (float64, on this rank's device)."""
        total = values.detach().to(self.device, torch.float64).clone()
        if self.distributed:
            dist.all_reduce(total, op=dist.ReduceOp.SUM)
        return total

    def global_mean_loss(self, loss_sum: torch.Tensor, count: int) -> torch.Tensor:
        """This rank's term of ``sum over all ranks / count over all ranks``, scaled by the world
        size because DDP averages gradients over ranks. With one process: ``loss_sum / count``."""
        total = self.all_sum(torch.tensor(float(count)))
        return loss_sum * (self.world_size / total.to(loss_sum.dtype))

    def wrap(self, model: nn.Module) -> nn.Module:
        """The module to train: ``DistributedDataParallel`` around ``model`` in a group, else ``model``."""
        if not self.distributed:
            return model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(model, device_ids=ids)

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()


def process_group_backend(device: torch.device) -> str:
    """The ``torch.distributed`` backend for training on ``device``: NCCL on CUDA, else gloo."""
    return "nccl" if device.type == "cuda" else "gloo"


def unwrapped(model: nn.Module) -> nn.Module:
    """The trained module itself, whether or not :meth:`DataParallel.wrap` put DDP around it."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


@contextmanager
def data_parallel(device: torch.device) -> Iterator[DataParallel]:
    """Join the ``torchrun`` process group if there is one (left again on the way out).

    ``device`` is where a single process would train; under torchrun a CUDA device becomes
    ``cuda:LOCAL_RANK`` with NCCL, a CPU run uses gloo.
    """
    if dist.is_initialized():  # a caller that set the group up itself
        yield DataParallel(dist.get_rank(), dist.get_world_size(), device)
        return
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        yield DataParallel(device=device)
        return
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(
                f"torchrun rank {rank}: LOCAL_RANK {local_rank} but torch sees {torch.cuda.device_count()} GPUs; "
                "start at most one process per GPU (--nproc-per-node)"
            )
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    dist.init_process_group(backend=process_group_backend(device))
    try:
        yield DataParallel(rank, world_size, device)
    finally:
        dist.destroy_process_group()

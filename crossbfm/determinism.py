"""Bit-reproducible torch sections: deterministic kernels and a fixed CPU thread count.

CPU reductions split work by thread, so the same computation on 1 and on 2 threads can differ in
the last bits. Stages that train or run torch models take their thread count as a parameter and
run inside :class:`DeterministicTorch`, so equal parameters give byte-identical artifacts whichever
process (a worker or the caller) runs the unit.
"""

from __future__ import annotations

import torch


class DeterministicTorch:
    """Deterministic kernels and a fixed thread count inside the block; previous settings restored."""

    def __init__(self, threads: int):
        self.threads = threads

    def __enter__(self) -> None:
        self._saved = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
        torch.set_num_threads(self.threads)
        torch.use_deterministic_algorithms(True)

    def __exit__(self, *_: object) -> None:
        torch.set_num_threads(self._saved[0])
        torch.use_deterministic_algorithms(self._saved[1])

"""The frame timeline every motion clip shares (human clips and each robot's retargeted copy)."""

from __future__ import annotations

import numpy as np


class ClipTimeline:
    """Frame indices and times of a clip; a subclass provides ``fps``, ``start_frame``, ``num_frames``.

    Frame ``i`` of a clip sits at ``i / fps`` seconds from the clip's start, so a robot's copy of
    a clip and the human clip share indices and timestamps exactly.
    """

    fps: float
    start_frame: int
    num_frames: int

    @property
    def frame_indices(self) -> np.ndarray:
        """``(T,)`` int64 index of every frame in the source clip."""
        return np.arange(self.start_frame, self.start_frame + self.num_frames, dtype=np.int64)

    @property
    def timestamps_s(self) -> np.ndarray:
        """``(T,)`` time of every frame from the clip's start [s]."""
        return self.frame_indices / self.fps

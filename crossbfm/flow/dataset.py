"""Training data of the latent generator: per-clip latents, motion features and behaviour modes.

:class:`FlowCorpus` holds, per clip, the robot-independent latent targets ``(T, 256)`` (the label
stage's G1 latents, which the encoder is distilled onto), the motion condition ``(T, 163)`` (one
robot's canonical frames on the same timeline) and the train / validation split. Each clip's mode
is parsed from its LAFAN1-style name (``walk1_subject1`` -> ``walk``); a name that does not parse
has no mode (the NULL token). :class:`ChunkSampler` draws chunks of ``H`` frames by choosing a clip
uniformly, then a start uniformly; clips shorter than ``H`` frames are left out.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crossbfm.datasets.canonical import CANONICAL_DIM
from crossbfm.datasets.catalog import parse_clip_name
from crossbfm.encoder.dataset import check_frame_array
from crossbfm.encoder.model import LATENT_DIM
from crossbfm.errors import InputError
from crossbfm.flow.model import FlowCondition


def clip_mode(clip: str) -> str | None:
    """The behaviour of a LAFAN1-style clip name (``walk1_subject1`` -> ``walk``), or ``None``."""
    try:
        return parse_clip_name(clip).behaviour
    except InputError:
        return None


@dataclass(frozen=True)
class FlowCorpus:
    """Latents and motion features of every clip, on one timeline per clip.

    Attributes:
        latents: ``latents[clip]`` float32 ``(T, 256)`` on the sphere of radius 16.
        motion: ``motion[clip]`` float32 ``(T, 163)``: the motion condition of each frame.
        train_clips / validation_clips: the ingest split (validation clips are held out whole).
    """

    latents: Mapping[str, np.ndarray]
    motion: Mapping[str, np.ndarray]
    train_clips: tuple[str, ...]
    validation_clips: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.train_clips:
            raise InputError("flow corpus has no training clips (ingest split)")
        for clip in self.train_clips + self.validation_clips:
            if clip not in self.latents or clip not in self.motion:
                raise InputError(f"clip {clip!r}: no latents or no motion features in the flow corpus")
            check_frame_array(self.latents[clip], LATENT_DIM, f"latents of clip {clip!r}")
            check_frame_array(self.motion[clip], CANONICAL_DIM, f"motion features of clip {clip!r}")
            if len(self.latents[clip]) != len(self.motion[clip]):
                raise InputError(
                    f"clip {clip!r}: {len(self.latents[clip])} latent frames but {len(self.motion[clip])} motion frames"
                )

    @property
    def modes(self) -> tuple[str, ...]:
        """Sorted behaviours of the training clips whose names parse."""
        return tuple(sorted({m for m in map(clip_mode, self.train_clips) if m is not None}))

    def mode_of(self, clip: str) -> str | None:
        """The clip's mode if the model knows it (a training behaviour), else ``None``."""
        mode = clip_mode(clip)
        return mode if mode in self.modes else None

    def clips_with_chunks(self, clips: Sequence[str], chunk_frames: int) -> tuple[str, ...]:
        """The clips of ``clips`` with at least one whole chunk."""
        return tuple(c for c in clips if len(self.latents[c]) >= chunk_frames)


@dataclass(frozen=True)
class ChunkBatch:
    """``B`` chunks: targets ``z_1`` ``(B, H, 256)`` and their full conditions."""

    target: torch.Tensor
    condition: FlowCondition

    def to(self, device: torch.device) -> ChunkBatch:
        return self._each(lambda v: v.to(device))

    def rows(self, chunks: slice) -> ChunkBatch:
        """The ``chunks`` of the batch (a data-parallel process's share)."""
        return self._each(lambda v: v[chunks])

    def _each(self, change: Callable[[torch.Tensor], torch.Tensor]) -> ChunkBatch:
        """``change`` applied to the targets and every given condition tensor."""
        c = self.condition
        changed = FlowCondition(
            *(None if v is None else change(v) for v in (c.mode, c.history, c.history_valid, c.motion, c.motion_valid))
        )
        return ChunkBatch(change(self.target), changed)


class ChunkSampler:
    """Chunks of ``chunk_frames`` latents with their 16-frame history, mode and motion."""

    def __init__(
        self,
        corpus: FlowCorpus,
        clips: Sequence[str],
        modes: Sequence[str],
        *,
        chunk_frames: int,
        history_frames: int,
    ) -> None:
        self.corpus = corpus
        self.clips = corpus.clips_with_chunks(clips, chunk_frames)
        if not self.clips:
            raise InputError(f"no clip among {list(clips)} has the {chunk_frames} frames of one chunk")
        self.modes = tuple(modes)
        self.chunk_frames = chunk_frames
        self.history_frames = history_frames

    def mode_row(self, clip: str) -> int:
        mode = clip_mode(clip)
        return self.modes.index(mode) if mode in self.modes else len(self.modes)

    def draw(self, rng: np.random.Generator, count: int) -> list[tuple[str, int]]:
        """``count`` ``(clip, start)`` pairs: a clip uniformly, then a start uniformly."""
        picks = []
        for index in rng.integers(0, len(self.clips), size=count):
            clip = self.clips[int(index)]
            picks.append((clip, int(rng.integers(0, len(self.corpus.latents[clip]) - self.chunk_frames + 1))))
        return picks

    def batch(self, picks: Sequence[tuple[str, int]]) -> ChunkBatch:
        """The chunks starting at ``picks``; history frames before the clip's start are masked."""
        h, hist = self.chunk_frames, self.history_frames
        target = np.zeros((len(picks), h, LATENT_DIM), np.float32)
        motion = np.zeros((len(picks), h, CANONICAL_DIM), np.float32)
        history = np.zeros((len(picks), hist, LATENT_DIM), np.float32)
        history_valid = np.zeros((len(picks), hist), bool)
        for row, (clip, start) in enumerate(picks):
            latents = self.corpus.latents[clip]
            target[row] = latents[start : start + h]
            motion[row] = self.corpus.motion[clip][start : start + h]
            available = min(start, hist)
            if available:
                history[row, hist - available :] = latents[start - available : start]
                history_valid[row, hist - available :] = True
        condition = FlowCondition(
            mode=torch.tensor([self.mode_row(clip) for clip, _ in picks], dtype=torch.int64),
            history=torch.from_numpy(history),
            history_valid=torch.from_numpy(history_valid),
            motion=torch.from_numpy(motion),
            motion_valid=torch.ones(len(picks), h, dtype=torch.bool),
        )
        return ChunkBatch(torch.from_numpy(target), condition)

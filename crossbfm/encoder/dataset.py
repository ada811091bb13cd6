"""Training data for the encoder: every robot's canonical frames on one timeline, shared G1 labels.

:class:`EncoderCorpus` holds in-memory arrays (``features[robot][clip]`` ``(T, 163)``,
``labels[clip]`` ``(T, 256)``, the train/validation split) and checks them once.
:class:`MultiRobotWindowDataset` cuts the training spans into windows: one window index gives the
same window for all R robots, each supervised by the same G1 label window.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crossbfm.datasets.canonical import CANONICAL_DIM
from crossbfm.encoder.model import LATENT_DIM
from crossbfm.errors import InputError


@dataclass(frozen=True)
class ClipSpan:
    """Frames ``[start, stop)`` of one clip used for training."""

    clip: str
    start: int
    stop: int

    @property
    def frames(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class EncoderCorpus:
    """Aligned canonical frames of every robot plus the G1 latent labels.

    Attributes:
        features: ``features[robot][clip]`` float32 ``(T_clip, 163)``.
        labels: ``labels[clip]`` float32 ``(T_clip, 256)``; G1 frame t labels every robot's frame t.
        train_clips / validation_clips: the ingest split.
    """

    features: Mapping[str, Mapping[str, np.ndarray]]
    labels: Mapping[str, np.ndarray]
    train_clips: tuple[str, ...]
    validation_clips: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.features:
            raise InputError("encoder corpus has no robots")
        if not self.train_clips:
            raise InputError("encoder corpus has no training clips (ingest split)")
        for clip in self.train_clips + self.validation_clips:
            if clip not in self.labels:
                raise InputError(f"clip {clip!r}: no latent labels (label stage)")
            label = self.labels[clip]
            check_frame_array(label, LATENT_DIM, f"labels of clip {clip!r}")
            for robot, clips in self.features.items():
                if clip not in clips:
                    raise InputError(f"clip {clip!r} robot {robot!r}: no canonical features (align stage)")
                check_frame_array(clips[clip], CANONICAL_DIM, f"features of clip {clip!r} robot {robot!r}")
                if len(clips[clip]) != len(label):
                    raise InputError(
                        f"clip {clip!r} robot {robot!r}: {len(clips[clip])} canonical frames but "
                        f"{len(label)} label frames; robots must share the G1 timeline"
                    )

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(sorted(self.features))

    def clip_frames(self, clip: str) -> int:
        return len(self.labels[clip])

    def full_spans(self) -> tuple[ClipSpan, ...]:
        """Every training clip whole."""
        return tuple(ClipSpan(clip, 0, self.clip_frames(clip)) for clip in self.train_clips)


def check_frame_array(array: np.ndarray, width: int, what: str) -> None:
    """``array`` is ``(T > 0, width)`` and finite; else an InputError naming ``what``, frame and column."""
    if array.ndim != 2 or array.shape[1] != width or len(array) == 0:
        raise InputError(f"{what}: shape {array.shape}, expected (T>0, {width})")
    bad = ~np.isfinite(array)
    if bad.any():
        frame, column = np.argwhere(bad)[0]
        raise InputError(f"{what}: non-finite value at frame {frame}, column {column}")


@dataclass(frozen=True)
class WindowBatch:
    """One optimisation batch: ``B`` windows x ``R`` robots stacked on the first axis."""

    features: torch.Tensor  # (B*R, T, 163)
    labels: torch.Tensor  # (B*R, T, 256)
    valid: torch.Tensor  # (B*R, T) bool

    def to(self, device: torch.device) -> WindowBatch:
        return WindowBatch(self.features.to(device), self.labels.to(device), self.valid.to(device))


class MultiRobotWindowDataset:
    """Windows of ``window_frames`` frames over training spans, the same for all robots.

    Each epoch re-cuts every span into non-overlapping windows at a random phase (seeded by
    ``(seed, epoch)``), so the windows differ between epochs while an epoch is reproducible. A span
    shorter than a window gives one short window, padded and masked.
    """

    def __init__(
        self,
        corpus: EncoderCorpus,
        robots: Sequence[str],
        spans: Sequence[ClipSpan],
        *,
        window_frames: int,
        seed: int,
    ) -> None:
        unknown = sorted(set(robots) - set(corpus.features))
        if unknown:
            raise InputError(f"robots {unknown} not in the corpus; robots: {list(corpus.robots)}")
        if not spans:
            raise InputError("no training spans")
        self.corpus = corpus
        self.robots = tuple(robots)
        self.spans = tuple(spans)
        self.window_frames = window_frames
        self.seed = seed
        self._windows = self.epoch_windows(0)

    def epoch_windows(self, epoch: int) -> np.ndarray:
        """``(N, 3)`` int64 rows ``(span index, first frame, frames)`` for one epoch."""
        rng = np.random.default_rng([self.seed, epoch, 0])
        rows = []
        for index, span in enumerate(self.spans):
            full, slack = divmod(span.frames, self.window_frames)
            if full == 0:
                rows.append((index, span.start, span.frames))
                continue
            offset = int(rng.integers(0, slack + 1))
            rows.extend((index, span.start + offset + k * self.window_frames, self.window_frames) for k in range(full))
        return np.asarray(rows, dtype=np.int64)

    def set_epoch(self, epoch: int) -> None:
        self._windows = self.epoch_windows(epoch)

    def __len__(self) -> int:
        return len(self._windows)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Window ``index``: features ``(R, T, 163)``, label ``(T, 256)``, valid frame count."""
        span_index, start, frames = (int(v) for v in self._windows[index])
        clip = self.spans[span_index].clip
        features = np.zeros((len(self.robots), self.window_frames, CANONICAL_DIM), np.float32)
        labels = np.zeros((self.window_frames, LATENT_DIM), np.float32)
        for r, robot in enumerate(self.robots):
            features[r, :frames] = self.corpus.features[robot][clip][start : start + frames]
        labels[:frames] = self.corpus.labels[clip][start : start + frames]
        return features, labels, frames

    def batches(self, epoch: int, batch_windows: int) -> Iterator[WindowBatch]:
        """Shuffled batches of ``batch_windows`` windows x R robots (the last one may be smaller)."""
        self.set_epoch(epoch)
        order = np.random.default_rng([self.seed, epoch, 1]).permutation(len(self))
        robots = len(self.robots)
        for first in range(0, len(order), batch_windows):
            items = [self[int(i)] for i in order[first : first + batch_windows]]
            features = np.concatenate([f for f, _, _ in items])  # (B*R, T, 163)
            labels = np.repeat(np.stack([z for _, z, _ in items]), robots, axis=0)
            counts = np.repeat([n for _, _, n in items], robots)
            valid = np.arange(self.window_frames)[None, :] < counts[:, None]
            yield WindowBatch(torch.from_numpy(features), torch.from_numpy(labels), torch.from_numpy(valid))

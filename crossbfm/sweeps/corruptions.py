"""The four retarget corruptions of the CrossBFM ablation, as pure functions on canonical frames.

Each acts on ONE robot's canonical encoder input ``(T, 163)`` (layout in
:mod:`crossbfm.datasets.canonical`), never on the G1 labels:

* ``bias``: a systematic per-joint offset, ``magnitude`` x the unit offset vector. The unit vector
  (:func:`joint_bias_vector`) is one fixed draw for the whole corpus (seeded), scaled to
  ``bias_rms_rad`` (paper: 0.027 rad) root-mean-square over the robot's present joint slots.
* ``noise``: Gaussian noise of standard deviation ``magnitude`` [rad], drawn per frame and joint
  from the clip's own generator (:func:`clip_rng`); the same standard draw is scaled by every sigma.
* ``shift``: a constant timing offset of ``magnitude`` = delta frames between input and label:
  the input shown at frame t is the clean frame ``t + delta`` (clamped at the clip ends), so a
  positive delta means the input runs ahead and :func:`crossbfm.align.phase.phase_scan` of
  (prediction, label) finds ``+delta``. The whole 163-d frame moves (a timing error moves every
  feature).
* ``clip_offset``: a shift by a per-clip offset drawn from U{-k, ..., k} (``magnitude`` = k),
  independently for each clip: the draw depends only on (seed, clip name) (:func:`clip_offset_frames`).
  Every k starts from the same generator state of the clip (common random numbers across the grid,
  like the noise draw), so a clip's offset grows roughly in proportion to k.

Joint corruptions change only the joint-angle slots whose presence mask is 1 and then recompute
the joint-slot velocities consistently: the velocity of the perturbation (central finite
difference, one-sided at the ends, x fps: the align stage's rule) is added, so a constant bias
leaves velocities unchanged and noise shows up in them as a noisy retargeter's would. Key-body
features are left as they are (they are not re-derived by forward kinematics), which keeps each
corruption confined to the joint channels it names.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Literal

import numpy as np

from crossbfm.align.features import time_derivative
from crossbfm.datasets.canonical import CANONICAL_DIM, JOINT_MASK, JOINT_POS, JOINT_VEL, NUM_SLOTS

CorruptionKind = Literal["clean", "bias", "noise", "shift", "clip_offset"]
CORRUPTION_KINDS: tuple[CorruptionKind, ...] = ("bias", "noise", "shift", "clip_offset")
MAGNITUDE_UNITS = {
    "clean": "",
    "bias": "x {bias_rms_rad:g} rad rms",
    "noise": "rad",
    "shift": "frames",
    "clip_offset": "frames",
}
PAPER_BIAS_RMS_RAD = 0.027


@dataclass(frozen=True)
class Corruption:
    """One grid point: a kind and its magnitude (bias multiple, sigma [rad], delta or k [frames])."""

    kind: CorruptionKind
    magnitude: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("clean",) + CORRUPTION_KINDS:
            raise ValueError(f"unknown corruption {self.kind!r}; kinds: {', '.join(CORRUPTION_KINDS)}")
        if self.kind in ("shift", "clip_offset") and self.magnitude != int(self.magnitude):
            raise ValueError(f"corruption {self.kind} needs a whole number of frames, got {self.magnitude}")
        if self.kind in ("noise", "clip_offset") and self.magnitude < 0:
            raise ValueError(f"corruption {self.kind} magnitude must be >= 0, got {self.magnitude}")

    @property
    def name(self) -> str:
        """Unit name: ``clean``, ``bias__x2``, ``noise__0.05``, ``shift__-4``, ``clip_offset__8``."""
        if self.kind == "clean":
            return "clean"
        value = f"x{self.magnitude:g}" if self.kind == "bias" else f"{self.magnitude:g}"
        return f"{self.kind}__{value}"


def stable_name_seed(name: str) -> int:
    """A 64-bit integer from a name (clip, stream; sha256), the same in every process and run."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")


def clip_rng(seed: int, clip: str, stream: str) -> np.random.Generator:
    """The generator of one clip for one purpose (``"noise"``, ``"clip_offset"``): independent of other clips."""
    return np.random.default_rng([seed, stable_name_seed(stream), stable_name_seed(clip)])


def clip_offset_frames(seed: int, clip: str, max_offset_frames: int) -> int:
    """The clip's offset drawn from U{-k, ..., k}, k = ``max_offset_frames``."""
    return int(clip_rng(seed, clip, "clip_offset").integers(-max_offset_frames, max_offset_frames + 1))


def joint_bias_vector(joint_present: np.ndarray, rms_rad: float, seed: int) -> np.ndarray:
    """The corpus' fixed per-joint offset ``(33,)`` [rad]: zero on absent slots, RMS ``rms_rad`` on present ones.

    Args:
        joint_present: ``(33,)`` presence mask of the robot's slots (1 present).
    """
    present = np.asarray(joint_present, dtype=np.float64) > 0.5
    if present.shape != (NUM_SLOTS,) or not present.any():
        raise ValueError(f"joint_present must be a (33,) mask with a present slot, got {joint_present!r}")
    draw = np.random.default_rng([seed, stable_name_seed("bias")]).standard_normal(NUM_SLOTS) * present
    return draw * (rms_rad / np.sqrt(np.mean(draw[present] ** 2)))


def joint_present_mask(frames: np.ndarray) -> np.ndarray:
    """``(33,)`` presence mask of one clip's frames ``(T, 163)`` (it is constant per robot)."""
    return (frames[0, JOINT_MASK] > 0.5).astype(np.float64)


def perturb_joint_positions(frames: np.ndarray, delta_rad: np.ndarray, fps_hz: float) -> np.ndarray:
    """Frames with ``delta_rad`` ``(T, 33)`` or ``(33,)`` added to the present joint slots, velocities kept consistent."""
    _check_frames(frames)
    mask = frames[:, JOINT_MASK].astype(np.float64)  # (T, 33)
    delta = np.broadcast_to(np.asarray(delta_rad, dtype=np.float64), mask.shape) * mask
    out = frames.astype(np.float64)
    out[:, JOINT_POS] += delta
    out[:, JOINT_VEL] += time_derivative(delta, fps_hz)
    return out.astype(np.float32)


def shift_frames(frames: np.ndarray, delta_frames: int) -> np.ndarray:
    """Input frame t = clean frame ``t + delta_frames``, clamped to the clip: ``(T, 163)`` -> ``(T, 163)``."""
    _check_frames(frames)
    source = np.clip(np.arange(len(frames)) + int(delta_frames), 0, len(frames) - 1)
    return frames[source]


def corrupt_clip(
    frames: np.ndarray,
    corruption: Corruption,
    *,
    clip: str,
    seed: int,
    fps_hz: float,
    bias_rad: np.ndarray | None = None,
) -> np.ndarray:
    """One clip's corrupted frames ``(T, 163)`` float32.

    Args:
        bias_rad: ``(33,)`` unit offset vector (:func:`joint_bias_vector`), needed for ``bias``.
    """
    kind, magnitude = corruption.kind, corruption.magnitude
    if kind == "clean":
        return np.asarray(frames, dtype=np.float32).copy()
    if kind == "bias":
        if bias_rad is None:
            raise ValueError("the bias corruption needs the corpus' bias vector (joint_bias_vector)")
        return perturb_joint_positions(frames, magnitude * bias_rad, fps_hz)
    if kind == "noise":
        draw = clip_rng(seed, clip, "noise").standard_normal((len(frames), NUM_SLOTS))
        return perturb_joint_positions(frames, magnitude * draw, fps_hz)
    if kind == "shift":
        return shift_frames(frames, int(magnitude))
    return shift_frames(frames, clip_offset_frames(seed, clip, int(magnitude)))


def _check_frames(frames: np.ndarray) -> None:
    if frames.ndim != 2 or frames.shape[1] != CANONICAL_DIM or len(frames) == 0:
        raise ValueError(f"canonical frames must be (T>0, {CANONICAL_DIM}), got {frames.shape}")

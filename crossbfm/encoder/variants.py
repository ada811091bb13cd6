"""The paper's encoder variants, all trained by the same code from one configuration.

A :class:`VariantSpec` says which robots train, which are scored, the model shape and which frames
are used. :func:`plan_variants` expands the stage's switches into specs with stable names:

* ``unified``: one encoder, every robot (the main result);
* ``per_robot__<robot>``: a separate, wider encoder (H = 512 in the paper) per robot;
* ``loro__<robot>``: leave one robot out, trained on the other R - 1, scored on all R;
* ``fraction__<f>``: data scaling, K non-overlapping 1.5-3 s segments per training clip adding
  up to the fraction f of its frames (every clip represented), see :func:`scaling_spans`; trained
  to the full corpus's number of optimizer steps (``fraction_budget="steps"``, so the comparison
  is about data, not budget) or for the same epochs over fewer windows (``"epochs"``);
* ``width__<H>``: trunk-width sweep;
* ``bidirectional``: the unified encoder without the causal mask.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from crossbfm.encoder.dataset import ClipSpan, EncoderCorpus
from crossbfm.encoder.model import EncoderConfig
from crossbfm.errors import ConfigError
from crossbfm.pipeline.stage import unit_name

FractionBudget = Literal["steps", "epochs"]


@dataclass(frozen=True)
class VariantSpec:
    name: str
    train_robots: tuple[str, ...]
    eval_robots: tuple[str, ...]
    model: EncoderConfig
    data_fraction: float | None = None
    """``None``: every training frame; else the data-scaling fraction."""
    fraction_budget: FractionBudget | None = None
    """Data scaling only: ``"steps"`` trains as many optimizer steps as the full corpus gets,
    ``"epochs"`` the same epochs over the subset's fewer windows."""


def plan_variants(
    robots: Sequence[str],
    base: EncoderConfig,
    *,
    unified: bool = True,
    per_robot_hidden: int | None = None,
    leave_one_robot_out: bool = False,
    data_fractions: Sequence[float] = (),
    widths: Sequence[int] = (),
    bidirectional: bool = False,
    fraction_budget: FractionBudget = "steps",
) -> list[VariantSpec]:
    """Specs in a fixed order; ``per_robot_hidden=None`` skips the per-robot encoders."""
    robots = tuple(sorted(robots))
    specs = [VariantSpec("unified", robots, robots, base)] if unified else []
    if per_robot_hidden is not None:
        wide = dataclasses.replace(base, hidden=per_robot_hidden)
        specs += [VariantSpec(unit_name("per_robot", r), (r,), (r,), wide) for r in robots]
    if leave_one_robot_out:
        if len(robots) < 2:
            raise ConfigError(f"leave-one-robot-out needs at least 2 robots, got {list(robots)}")
        specs += [VariantSpec(unit_name("loro", r), tuple(o for o in robots if o != r), robots, base) for r in robots]
    for fraction in data_fractions:
        if not 0.0 < fraction <= 1.0:
            raise ConfigError(f"data fraction {fraction} must lie in (0, 1]")
        name = unit_name("fraction", f"{fraction:g}")
        specs.append(VariantSpec(name, robots, robots, base, fraction, fraction_budget))
    specs += [
        VariantSpec(unit_name("width", str(w)), robots, robots, dataclasses.replace(base, hidden=w)) for w in widths
    ]
    if bidirectional:
        specs.append(VariantSpec("bidirectional", robots, robots, dataclasses.replace(base, causal=False)))
    names = [s.name for s in specs]
    if len(set(names)) != len(names) or not specs:
        raise ConfigError(f"encoder variants must be distinct and at least one: {names}")
    return specs


def segment_lengths(target: int, min_frames: int, max_frames: int, rng: np.random.Generator) -> list[int]:
    """Random lengths in ``[min_frames, max_frames]`` adding up to ``target`` (one shorter if ``target < min``)."""
    if target < min_frames:
        return [target]
    count = -(-target // max_frames)
    lengths = np.full(count, min_frames)
    room = max_frames - min_frames
    extra = target - count * min_frames
    while extra > 0:  # hand out the frames above the minimum at random, never past the maximum
        open_ = np.flatnonzero(lengths < max_frames)
        share = rng.multinomial(extra, np.full(len(open_), 1.0 / len(open_)))
        added = np.minimum(share, room - (lengths[open_] - min_frames))
        lengths[open_] += added
        extra -= int(added.sum())
    return [int(v) for v in rng.permutation(lengths)]


def scaling_spans(
    corpus: EncoderCorpus,
    fraction: float,
    *,
    fps_hz: float,
    seed: int,
    min_segment_s: float = 1.5,
    max_segment_s: float = 3.0,
) -> tuple[ClipSpan, ...]:
    """Non-overlapping segments of 1.5-3 s per training clip covering ``round(fraction * T_clip)`` frames.

    Every clip keeps at least one frame. A clip whose share is under 1.5 s gets one shorter
    segment. Segment lengths and the gaps between segments are drawn from ``(seed, clip index)``.
    """
    min_frames, max_frames = round(min_segment_s * fps_hz), round(max_segment_s * fps_hz)
    spans = []
    for index, clip in enumerate(corpus.train_clips):
        rng = np.random.default_rng([seed, index])
        frames = corpus.clip_frames(clip)
        lengths = segment_lengths(max(1, round(fraction * frames)), min_frames, max_frames, rng)
        free = frames - sum(lengths)
        # Split the unused frames into len(lengths) + 1 gaps (before, between, after), uniformly.
        cuts = np.sort(rng.integers(0, free + 1, size=len(lengths)))
        gaps = np.diff(np.concatenate([[0], cuts]))
        start = 0
        for gap, length in zip(gaps, lengths, strict=True):
            start += int(gap)
            spans.append(ClipSpan(clip, start, start + length))
            start += length
    return tuple(spans)

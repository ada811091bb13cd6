"""Columns of the encoder-variant tables that compare variants, computed from their stored files.

The encoder stage trains each variant in its own cached unit; what needs several units (or the
corpus beside them) is computed here, in the stage's ``finalize``, so adding a column never
retrains a variant:

* :func:`cross_encoder_tables`: separately trained per-robot encoders, each on its own robot's
  frames (robot a's encoder on a's frames vs robot b's encoder on b's frames, the same validation
  frames), scored like one encoder (:func:`crossbfm.encoder.metrics.latent_metrics`): the paper's
  per-robot agreement, to set against the unified encoder's.
* :func:`held_out_columns`: a leave-one-robot-out variant's held-out robot on its own: its
  alignment, its agreement with the seen robots, the share of the unified encoder's alignment it
  retains, and its morphology distance to the nearest training robot.
* :func:`robot_morphology` / :func:`morphology_distance`: which joint slots a robot fills and
  the lengths of its rigid limb segments (in robot heights, ``SCALE``), from its canonical frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from crossbfm.datasets.canonical import JOINT_MASK, KEY_MASK, KEY_POS, NUM_KEY_BODIES
from crossbfm.encoder.dataset import EncoderCorpus
from crossbfm.encoder.metrics import latent_metrics, pair_name, predict_clips
from crossbfm.encoder.model import CrossEmbodimentEncoder
from crossbfm.robots.slots import JOINT_SLOTS, KEY_BODY_INDEX, SIDES

ROOT = "root"
SEGMENTS: tuple[tuple[str, str, str], ...] = tuple(
    (f"{side}_{name}", start if start == ROOT else f"{side}_{start}", f"{side}_{end}")
    for side in SIDES
    for name, start, end in (("thigh", ROOT, "knee"), ("shank", "knee", "foot"), ("forearm", "elbow", "arm_tip"))
)
"""``(segment, from, to)``: root to knee, knee to foot (ankle), elbow to arm tip (wrist), per side.
Knee-foot and elbow-wrist are rigid links; root-knee changes a little with the hip angles (the
median over the corpus is taken)."""


def cross_encoder_tables(
    models: Mapping[str, CrossEmbodimentEncoder],
    corpus: EncoderCorpus,
    *,
    context_frames: int,
    seed: int,
    clips: Sequence[str] | None = None,
) -> dict[str, dict[str, float]]:
    """Alignment / agreement tables of robot r's encoder ``models[r]`` on r's frames, for each r.

    ``agreement[a|b]`` is the mean cosine between ``models[a]`` on a's frames and ``models[b]``
    on b's, frame by frame; the random-latent baselines are those of
    :func:`~crossbfm.encoder.metrics.latent_metrics` (the same draws as a unified encoder's).
    """
    clips = corpus.validation_clips if clips is None else tuple(clips)
    if not clips:
        raise ValueError("no clips to compare the per-robot encoders on (the ingest split has no validation clips)")
    predictions = {
        robot: predict_clips(model, corpus, clips, [robot], context_frames=context_frames)[robot]
        for robot, model in models.items()
    }
    labels = np.concatenate([corpus.labels[clip] for clip in clips])
    return latent_metrics(predictions, labels, seed=seed)


@dataclass(frozen=True)
class Morphology:
    """What the canonical frames say about a robot's body."""

    slots: frozenset[str]
    """Joint slots the robot fills (presence mask set on most frames)."""
    segments: Mapping[str, float]
    """Median length of each segment in :data:`SEGMENTS` whose ends are both key bodies of the
    robot, in robot heights (``SCALE``, the canonical frames' length unit)."""


def robot_morphology(frames: Sequence[np.ndarray]) -> Morphology:
    """:class:`Morphology` from a robot's canonical frames (a list of ``(T, 163)`` clips)."""
    stacked = np.concatenate(frames)
    slots = frozenset(
        s for s, present in zip(JOINT_SLOTS, np.median(stacked[:, JOINT_MASK], axis=0) > 0.5, strict=True) if present
    )
    key_present = np.median(stacked[:, KEY_MASK], axis=0) > 0.5
    positions = stacked[:, KEY_POS].reshape(-1, NUM_KEY_BODIES, 3)

    def point(body: str) -> np.ndarray | None:
        if body == ROOT:
            return np.zeros((len(stacked), 3), np.float32)  # key bodies are relative to the root
        index = KEY_BODY_INDEX[body]
        return positions[:, index] if key_present[index] else None

    segments = {}
    for name, start, end in SEGMENTS:
        a, b = point(start), point(end)
        if a is not None and b is not None:
            segments[name] = float(np.median(np.linalg.norm(b - a, axis=1)))
    return Morphology(slots, segments)


def morphology_distance(a: Morphology, b: Morphology) -> dict[str, float]:
    """``slots``: 1 - Jaccard index of the filled joint slots; ``segments``: mean ``|ln(l_a / l_b)|``
    over the segments both robots have (1 where they share none); ``distance``: their sum.
    0 for the same body, larger the more the robots differ; unitless."""
    union = a.slots | b.slots
    slots = 1.0 - len(a.slots & b.slots) / len(union) if union else 0.0
    shared = sorted(set(a.segments) & set(b.segments))
    ratios = [abs(np.log(a.segments[s] / b.segments[s])) for s in shared if a.segments[s] > 0 and b.segments[s] > 0]
    segments = float(np.mean(ratios)) if ratios else 1.0
    return {"slots": slots, "segments": segments, "distance": slots + segments}


def held_out_columns(
    metrics: Mapping[str, Any],
    unified: Mapping[str, Any] | None,
    morphologies: Mapping[str, Morphology],
) -> dict[str, Any]:
    """The held-out robot's own columns for a leave-one-robot-out variant's ``metrics``.

    Every figure about the held-out robot comes from its own frames (``alignment[held]``); the
    seen robots' figures are separate columns. ``retained`` = held-out alignment / the unified
    encoder's alignment for that robot (``None`` without a unified variant); the nearest training
    robot is the one of smallest :func:`morphology_distance`.
    """
    (held,) = metrics["held_out_robots"]
    seen = sorted(metrics["train_robots"])
    alignment = metrics["alignment"]
    unified_alignment = (unified or {}).get("alignment", {}).get(held)
    distances = {robot: morphology_distance(morphologies[held], morphologies[robot]) for robot in seen}
    nearest = min(seen, key=lambda robot: (distances[robot]["distance"], robot))
    return {
        "held_out_robot": held,
        "held_out_alignment": alignment[held],
        "held_out_alignment_random": metrics["alignment_random"][held],
        "held_out_agreement_with_seen": float(
            np.mean([metrics["agreement"][pair_name(*sorted((held, s)))] for s in seen])
        ),
        "seen_alignment": float(np.mean([alignment[s] for s in seen])),
        "unified_alignment": unified_alignment,
        "retained": None if not unified_alignment else alignment[held] / unified_alignment,
        "nearest_training_robot": nearest,
        "morphology_distance": distances[nearest],
    }


def _cell(value: float | None, digits: int = 3) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def variants_markdown(rows: Mapping[str, Mapping[str, Any]], comparisons: Mapping[str, Any]) -> str:
    """``variants.md``: the summary per variant, per variant and robot, then the comparisons.

    ``rows`` are the units' metrics by variant; ``comparisons`` holds ``per_robot_cross_encoder``
    (:func:`cross_encoder_tables`) and ``held_out`` (``{variant: held_out_columns(...)}``) where
    those variants exist.
    """
    lines = [
        "## Variants",
        "",
        "| variant | trained on | H | causal | data | budget | optimizer steps | windows x epochs "
        "| alignment | agreement | alignment random | agreement random |",
        "|" + "---|" * 12,
    ]
    for name, m in rows.items():
        fraction = m.get("data_fraction")
        lines.append(
            f"| {name} | {','.join(m['train_robots'])} | {m['hidden']} | {m['causal']} "
            f"| {'all' if fraction is None else f'{fraction:g}'} | {m.get('fraction_budget') or ''} "
            f"| {m.get('optimizer_steps', '')} | {m['windows_per_epoch']} x {m['epochs']} | "
            + " | ".join(
                _cell(m.get(k))
                for k in ("alignment_mean", "agreement_mean", "alignment_random_mean", "agreement_random_mean")
            )
            + " |"
        )
    lines += [
        "",
        "## Per robot (validation clips)",
        "",
        "| variant | robot | trained on it | alignment | alignment random | agreement with the others | agreement random |",
        "|" + "---|" * 7,
    ]
    for name, m in rows.items():
        for robot, value in m.get("alignment", {}).items():
            pairs = [p for p in m["agreement"] if robot in p.split("|")]
            agreement = float(np.mean([m["agreement"][p] for p in pairs])) if pairs else None
            random = float(np.mean([m["agreement_random"][p] for p in pairs])) if pairs else None
            lines.append(
                f"| {name} | {robot} | {'yes' if robot in m['train_robots'] else 'no'} | {_cell(value)} "
                f"| {_cell(m['alignment_random'][robot])} | {_cell(agreement)} | {_cell(random)} |"
            )
    cross = comparisons.get("per_robot_cross_encoder")
    if cross:
        unified = rows.get("unified", {}).get("agreement", {})
        lines += [
            "",
            "## Per-robot encoders: cross-encoder agreement",
            "",
            "Robot a's own encoder on a's frames against robot b's own encoder on b's frames (same frames).",
            "",
            "| pair | per-robot encoders | unified encoder | random latent |",
            "|---|---|---|---|",
        ]
        for pair, value in cross["agreement"].items():
            lines.append(
                f"| {pair} | {_cell(value)} | {_cell(unified.get(pair))} | {_cell(cross['agreement_random'][pair])} |"
            )
    held_out = comparisons.get("held_out")
    if held_out:
        lines += [
            "",
            "## Leave one robot out: the held-out robot",
            "",
            "Retained = held-out alignment / the unified encoder's alignment for that robot. Morphology "
            "distance to the nearest training robot = (1 - Jaccard of joint slots) + mean |ln| of limb "
            "segment length ratios (in robot heights).",
            "",
            "| variant | held-out robot | alignment | alignment random | unified alignment | retained "
            "| agreement with seen | seen robots' alignment | nearest training robot | morphology distance (slots + segments) |",
            "|" + "---|" * 10,
        ]
        for name, c in held_out.items():
            d = c["morphology_distance"]
            lines.append(
                f"| {name} | {c['held_out_robot']} | {_cell(c['held_out_alignment'])} | {_cell(c['held_out_alignment_random'])} "
                f"| {_cell(c['unified_alignment'])} | {_cell(c['retained'])} | {_cell(c['held_out_agreement_with_seen'])} "
                f"| {_cell(c['seen_alignment'])} | {c['nearest_training_robot']} "
                f"| {d['distance']:.3f} ({d['slots']:.3f} + {d['segments']:.3f}) |"
            )
    return "\n".join(lines) + "\n"

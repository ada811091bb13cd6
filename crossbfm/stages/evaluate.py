"""Evaluate stage: closed-loop tracking and reward prompting with the trackers, and the decoding probe.

Units:

* ``<robot>__<conditioning>__seed<k>__tracking``: the tracker of the tracker stage, rolled out
  with randomisation and noise off on every train and validation clip (:mod:`crossbfm.evaluate.rollout`).
  The latent-conditioned policy is fed (a) the oracle G1 labels z*, (b) the robot's own causal
  encoder output ẑ on the reference (what a stream of it gives), (c) two random baselines: one
  random direction on the radius-16 sphere held per clip, and z* of shuffled frames. The
  joint-conditioned policy tracks the same clips. Metrics per split and feed: joint MAE [rad],
  ``mpjpe_local`` [m], fall rate.
* ``<robot>__latent__seed<k>__reward``: the 41-task reward suite (:mod:`crossbfm.evaluate.reward_suite`);
  each task's target-side prompt (the robot's encoder over its cached train corpus) and source-side
  prompt (the G1 labels over G1's states) held for 300 steps, scored on the second half
  (:mod:`crossbfm.evaluate.reward_eval`); the robot's quantile-transported arm bands in ``bands.md``.
* ``<robot>__probe``: a decoder trained on the train clips maps z to the robot's pose (slot angles,
  key bodies in the heading frame); validation errors with z*, ẑ and random z (:mod:`crossbfm.evaluate.probe`).

``finalize`` writes ``report.md`` and ``report.csv``: tracking (joint vs latent, Δ_cond = latent −
joint, the paper's gap closed = (random − inferred) / (random − oracle)), generalisation (train vs
validation, oracle vs inferred), reward prompting (source vs target per category, gain) and the
probe, each table with the budget its trackers came from; ``learning_curves.png`` from the trackers.
Goal reaching (issue 12) is not built yet.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitSpec, unit_name

TRACKING = "tracking"
PROBE = "probe"
REWARD = "reward"
MODES = (TRACKING, REWARD, PROBE)
FEEDS = ("oracle", "encoder", "random_held", "random_shuffled")
"""What the latent-conditioned policy is fed in tracking."""
SPLITS = ("train", "validation")


@dataclass(frozen=True, kw_only=True)
class EvaluateParams(Params):
    modes: tuple[str, ...] = MODES
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    """Seeds the random baselines and the probe."""
    probe_epochs: int = 200
    hold_steps: int = 300
    """Control steps each reward prompt is held (the paper's 300 = 6 s); scored on the second half."""
    threads: int = 1


class EvaluateStage(Stage):
    name = "evaluate"
    Params = EvaluateParams
    inputs = ("ingest", "retarget", "align", "label", "encoder", "tracker")
    libraries = ("numpy", "torch", "mujoco", "mjlab", "mujoco-warp", "warp-lang", "rsl-rl-lib")
    description = "closed-loop tracking (4 latent feeds) and reward prompting with the trackers, decoding probe, report"
    unit_scoped_params = ("modes",)

    def validate(self, ctx: StageContext) -> None:
        p: EvaluateParams = ctx.params
        bad = sorted(set(p.modes) - set(MODES))
        if bad or not p.modes:
            raise ConfigError(
                f"evaluate.modes {list(p.modes)}: choose from {list(MODES)} (goal reaching: not built yet)"
            )
        if p.hold_steps < 2 or p.probe_epochs < 1:
            raise ConfigError(
                f"evaluate.hold_steps >= 2 and evaluate.probe_epochs >= 1 needed; got {p.hold_steps}, {p.probe_epochs}"
            )
        if "unified" not in ctx.input("encoder").unit_names:
            raise InputError("evaluate needs the encoder stage's 'unified' variant (encoder.unified = true)")

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        p: EvaluateParams = ctx.params
        clips = _clips(ctx)
        specs = []
        robots = sorted({n.split("__")[0] for n in ctx.input("tracker").unit_names})
        for robot in robots:
            reads = {
                "ingest": None,
                "retarget": tuple(unit_name(c, robot) for c in clips),
                "align": tuple(unit_name(c, robot) for c in clips),
                "label": tuple(clips),
                "encoder": ("unified",),
            }
            if PROBE in p.modes:
                specs.append(
                    UnitSpec(
                        unit_name(robot, PROBE), reads={**reads, "tracker": ()}, labels={"robot": robot, "mode": PROBE}
                    )
                )
            for tracker in ctx.input("tracker").unit_names:
                if tracker.split("__")[0] != robot:
                    continue
                modes = [m for m in (TRACKING, REWARD) if m in p.modes]
                if tracker.split("__")[1] != "latent":
                    modes = [m for m in modes if m != REWARD]  # prompting needs the latent-conditioned policy
                for mode in modes:
                    mode_reads = {**reads, "tracker": (tracker,)}
                    if mode == REWARD:  # the source side prompts from G1's states
                        mode_reads["retarget"] = tuple(
                            sorted({*reads["retarget"], *(unit_name(c, "g1") for c in clips)})
                        )
                    specs.append(
                        UnitSpec(
                            f"{tracker}__{mode}",
                            reads=mode_reads,
                            labels={"robot": robot, "tracker": tracker, "mode": mode},
                        )
                    )
        return specs

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping:
        import os

        os.environ.setdefault("WARP_CACHE_PATH", str(ctx.workspace / "cache" / "warp"))
        out_dir.mkdir(parents=True, exist_ok=True)
        if unit.labels["mode"] == PROBE:
            metrics = _probe(ctx, unit.labels["robot"])
        elif unit.labels["mode"] == REWARD:
            metrics = _reward(ctx, unit.labels["robot"], unit.labels["tracker"], out_dir)
        else:
            metrics = _tracking(ctx, unit.labels["robot"], unit.labels["tracker"], out_dir)
        metrics["skipped_clips"] = skipped_clips(ctx)
        (out_dir / "metrics.json").write_text(json.dumps(metrics, sort_keys=True, indent=1, allow_nan=True) + "\n")
        return _finite(metrics)

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping:
        from crossbfm.evaluate.report import write_learning_curves, write_report

        rows = {name: dict(record.metrics) for name, record in units.items()}
        write_learning_curves(ctx.input("tracker"), out_dir / "learning_curves.png")
        return write_report(rows, out_dir)


def _clips(ctx: StageContext) -> tuple[str, ...]:
    split = _split(ctx)
    return split["train"] + split["validation"]


def skipped_clips(ctx: StageContext) -> dict[str, str]:
    """Clips left out of evaluation, with the reason: shorter than the encoder's context window."""
    catalog = json.loads(ctx.input("ingest").file("catalog.json").read_text())
    rows = catalog["clips"] if isinstance(catalog, dict) else catalog
    window = int(ctx.input("encoder").params["context_frames"])
    return {
        r["clip"]: f"{r['num_frames']} frames, shorter than the encoder window of {window}"
        for r in rows
        if r.get("num_frames", window) < window
    }


def _split(ctx: StageContext) -> dict[str, tuple[str, ...]]:
    from crossbfm.stages.encoder import read_split

    train, validation, _ = read_split(ctx.input("ingest").file("catalog.json"))
    skipped = skipped_clips(ctx)
    return {
        "train": tuple(c for c in train if c not in skipped),
        "validation": tuple(c for c in validation if c not in skipped),
    }


def _tracking(ctx: StageContext, robot_name: str, tracker: str, out_dir: Path) -> dict:
    from crossbfm.evaluate.rollout import TrackerRollout, summarise
    from crossbfm.robots import compile_robot
    from crossbfm.stages.retarget import recorded_robot
    from crossbfm.stages.tracker import build_references, resolve_device
    from crossbfm.tracker.corpus import write_corpus

    p: EvaluateParams = ctx.params
    robot = compile_robot(recorded_robot(ctx.input("retarget"), robot_name))
    splits = _split(ctx)
    clips = splits["train"] + splits["validation"]
    references = build_references(ctx, robot, clips)  # oracle latents (tracker.latent_source's default)
    corpus = out_dir / "reference.npz"
    write_corpus(corpus, references)
    tracker_entry = ctx.input("tracker")
    policy = tracker_entry.unit_dir(tracker) / "policy.pt"
    rollout = TrackerRollout(robot, policy, corpus, device=resolve_device(p.device))
    try:
        feeds = (
            {"reference": None}
            if rollout.conditioning == "joint"
            else _latent_feeds(ctx, robot, references, clips, p.seed)
        )
        oracle = rollout.latent_table.clone()
        result: dict = {"robot": robot_name, "tracker": tracker, "conditioning": rollout.conditioning, "feeds": {}}
        for feed, table in feeds.items():
            if table is not None:
                rollout.latent_table[:] = table
            per_clip = rollout.run()
            rollout.latent_table[:] = oracle
            result["feeds"][feed] = {split: summarise(per_clip, list(names)) for split, names in splits.items()}
            result["feeds"][feed]["per_clip"] = [r.__dict__ for r in per_clip]
    finally:
        rollout.close()
    tracker_metrics = json.loads((tracker_entry.unit_dir(tracker) / "metrics.json").read_text())
    result["budget"] = tracker_metrics["budget"]
    return result


def _latent_feeds(ctx: StageContext, robot, references, clips: Sequence[str], seed: int) -> dict:
    """``feed -> (N, 256)`` latent table over the evaluation corpus rows (clips in order)."""
    import numpy as np
    import torch

    from crossbfm.datasets.reference_motion import resample_latent
    from crossbfm.evaluate.probe import random_latents
    from crossbfm.stages.encoder import read_split
    from crossbfm.stages.tracker import encode_clip, unified_encoder
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    oracle = np.concatenate([r.latent for r in references])
    encoder = unified_encoder(ctx)
    _, _, fps = read_split(ctx.input("ingest").file("catalog.json"))
    inferred = [
        resample_latent(
            encode_clip(ctx, encoder, clip, robot.name), fps, CONTROL_RATE_HZ, f"clip {clip!r} robot {robot.name!r} ẑ"
        )
        for clip in clips
    ]
    held = random_latents(len(references), seed=seed)
    held_rows = np.concatenate([np.repeat(held[i : i + 1], r.num_frames, axis=0) for i, r in enumerate(references)])
    shuffled = oracle[np.random.default_rng(seed).permutation(len(oracle))]
    tables = {
        "oracle": oracle,
        "encoder": np.concatenate(inferred),
        "random_held": held_rows,
        "random_shuffled": shuffled,
    }
    return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in tables.items()}


def _reward(ctx: StageContext, robot_name: str, tracker: str, out_dir: Path) -> dict:
    """Reward prompting: target-side prompts from the robot's encoder over its cached train corpus,
    source-side from the G1 labels over G1's states; both held 300 steps on the robot."""
    import numpy as np

    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.evaluate.bands import G1_ARM_BANDS, bands_table, transport_bands
    from crossbfm.evaluate.features import RewardFeatures, motion_features
    from crossbfm.evaluate.prompts import reward_prompts
    from crossbfm.evaluate.reward_eval import evaluate_prompts
    from crossbfm.evaluate.rollout import TrackerRollout
    from crossbfm.robots import compile_robot
    from crossbfm.stages.label import LABELS_FILE
    from crossbfm.stages.retarget import MOTION_FILE, recorded_robot
    from crossbfm.stages.tracker import build_references, encode_clip, resolve_device, unified_encoder
    from crossbfm.tracker.corpus import write_corpus

    robot = compile_robot(recorded_robot(ctx.input("retarget"), robot_name))
    clips = _split(ctx)["train"]
    retarget = ctx.input("retarget")

    def features(robot_of: str) -> RewardFeatures:
        motions = [read_robot_motion(retarget.unit_dir(unit_name(c, robot_of)) / MOTION_FILE) for c in clips]
        return RewardFeatures.concatenate([motion_features(m) for m in motions])

    def arm_heights(f: RewardFeatures):
        tips = [h for h in (f.left_arm_tip_height_m, f.right_arm_tip_height_m) if h is not None]
        return np.concatenate(tips) if tips else None

    target_features, g1_features = features(robot_name), features("g1")
    robot_arms = arm_heights(target_features)
    bands = None if robot_arms is None else transport_bands(arm_heights(g1_features), robot_arms)
    encoder = unified_encoder(ctx)
    target_latents = np.concatenate([encode_clip(ctx, encoder, c, robot_name) for c in clips])
    source_latents = np.concatenate([read_latent_labels(ctx.input("label").unit_dir(c) / LABELS_FILE) for c in clips])
    target = reward_prompts(target_latents, target_features, bands)
    source = reward_prompts(source_latents, g1_features, G1_ARM_BANDS)
    corpus = out_dir / "reference.npz"
    write_corpus(corpus, build_references(ctx, robot, clips[:1]))  # the start pose: the first train clip's first frame
    tasks = [t for t in target if target[t] is not None and source.get(t) is not None]
    if not tasks:
        return {"robot": robot_name, "tracker": tracker, "reward": {"tasks": {}, "not_prompted": sorted(target)}}
    rollout = TrackerRollout(
        robot,
        ctx.input("tracker").unit_dir(tracker) / "policy.pt",
        corpus,
        device=resolve_device(ctx.params.device),
        num_envs=2 * len(tasks),
        prompting=True,
        episode_steps=ctx.params.hold_steps,
    )
    try:
        result = evaluate_prompts(rollout, source, target, bands, robot.key_present, steps=ctx.params.hold_steps)
    finally:
        rollout.close()
    if bands is not None:
        (out_dir / "bands.md").write_text(bands_table({robot_name: bands}) + "\n")
    budget = json.loads((ctx.input("tracker").unit_dir(tracker) / "metrics.json").read_text())["budget"]
    return {"robot": robot_name, "tracker": tracker, "reward": result, "budget": budget}


def _probe(ctx: StageContext, robot: str) -> dict:
    import numpy as np

    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.encoder.streaming import encode_sequence
    from crossbfm.evaluate.probe import probe_errors, probe_targets, random_latents, train_probe
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.label import LABELS_FILE
    from crossbfm.stages.tracker import unified_encoder

    p: EvaluateParams = ctx.params
    scale_m = json.loads(ctx.input("align").file("robot_stats.json").read_text())[robot]["scale_m"]
    model, context_frames = unified_encoder(ctx)
    data = {}
    for split, clips in _split(ctx).items():
        frames = [read_canonical(ctx.input("align").unit_dir(unit_name(c, robot)) / CANONICAL_FILE) for c in clips]
        labels = [read_latent_labels(ctx.input("label").unit_dir(c) / LABELS_FILE) for c in clips]
        inferred = [encode_sequence(model, f, context_frames=context_frames) for f in frames]
        targets, mask = probe_targets(np.concatenate(frames), scale_m)
        data[split] = {
            "oracle": np.concatenate(labels),
            "encoder": np.concatenate(inferred),
            "targets": targets,
            "mask": mask,
        }
    train = data["train"]
    probe = train_probe(
        train["oracle"], train["targets"], train["mask"], epochs=p.probe_epochs, seed=p.seed, threads=p.threads
    )
    validation = data["validation"]
    feeds = {
        "oracle": validation["oracle"],
        "encoder": validation["encoder"],
        "random": random_latents(len(validation["oracle"]), seed=p.seed),
    }
    errors = {feed: probe_errors(probe, z, validation["targets"], validation["mask"]) for feed, z in feeds.items()}
    return {"robot": robot, "probe": errors, "probe_epochs": p.probe_epochs}


def _finite(value):
    """Metrics for the manifest (canonical JSON allows no NaN): NaN becomes None."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items() if k != "per_clip"}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value

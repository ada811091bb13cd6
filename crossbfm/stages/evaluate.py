"""Evaluate stage: closed-loop tracking and reward prompting with the trackers, and the decoding probe.

Units:

* ``<robot>__<conditioning>__seed<k>__tracking``: the tracker of the tracker stage, rolled out
  with randomisation and noise off on every train and validation clip (:mod:`crossbfm.evaluate.rollout`).
  The latent-conditioned policy is fed (a) the oracle G1 labels z*, (b) the robot's own causal
  encoder output ẑ on the reference (what a stream of it gives), (c) two random baselines: one
  random direction on the radius-16 sphere held per clip, and z* of shuffled frames. The
  joint-conditioned policy tracks the same clips. Metrics per split and feed: joint MAE [rad],
  ``mpjpe_local`` [m], fall rate. The executed ``qpos`` of every feed goes to ``rollout.npz`` on
  the rows of the unit's ``reference.npz`` (``pipeline view --rollout FEED`` shows it beside its reference).
* ``<robot>__latent__seed<k>__goal``: goal reaching (:mod:`crossbfm.evaluate.goal`). Goal poses
  drawn (seeded) from validation frames that end a full encoder window; z_goal = the robot's encoder
  on that window. Each of ``goal_sequences`` envs starts standing and is prompted with its
  ``goals_per_sequence`` goals, ``goal_steps`` each, switching by slerp on the radius-16 sphere over
  ``goal_transition_steps``; as many envs again hold random latents on the same schedule (baseline).
  Metrics: joint MAE to the goal over the last second (``goal_window_steps``) before each switch, falls, peak joint
  acceleration during the transitions; beside them the standing pose's own MAE to the goals.
* ``<robot>__latent__seed<k>__reward``: the 41-task reward suite (:mod:`crossbfm.evaluate.reward_suite`);
  each task's target-side prompt (the robot's encoder over its cached train corpus) and source-side
  prompt (the G1 labels over G1's states) held for 300 steps, scored on the second half
  (:mod:`crossbfm.evaluate.reward_eval`); the robot's quantile-transported arm bands in ``bands.md``.
* ``<robot>__latent__seed<k>__variant__<variant>``: closed-loop columns of the encoder variants
  (:func:`closed_loop_variants`): the same tracking rollouts as the tracking unit, the
  latent-conditioned tracker fed that variant's streaming causal ẑ instead of the unified
  encoder's (per-robot encoders on their own robot, a leave-one-robot-out variant on its held-out
  robot, data-scaling fractions and widths on every robot they score). Bidirectional variants
  cannot stream causally: no unit, the report marks them "not applicable (not causal)".
* ``<robot>__probe``: a decoder trained on the train clips maps z to the robot's pose (slot angles,
  key bodies in the heading frame); validation errors with z*, ẑ and random z (:mod:`crossbfm.evaluate.probe`).

Reward tasks a robot lacks the key bodies for (arm tips, knees) are listed as not applicable, not scored.

``finalize`` writes ``report.md`` and ``report.csv``: tracking (joint vs latent, Δ_cond = latent −
joint, the paper's gap closed = (random − inferred) / (random − oracle)), generalisation (train vs
validation, oracle vs inferred), goal reaching, reward prompting (source vs target per category,
gain), the encoder variants' closed-loop tracking and the probe, each table with the budget its
trackers came from; ``learning_curves.png`` from the trackers.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, StageEntry, UnitRecord, UnitSpec, unit_name
from crossbfm.stages.tracker import ENCODER_VARIANT

TRACKING = "tracking"
PROBE = "probe"
REWARD = "reward"
GOAL = "goal"
VARIANTS = "variants"
MODES = (TRACKING, GOAL, REWARD, VARIANTS, PROBE)
POLICY_MODES = (TRACKING, GOAL, REWARD, VARIANTS)
"""Modes that roll a tracker out; all but tracking need the latent-conditioned one."""
VARIANT_UNIT = "variant"
"""Variant units are named ``<tracker>__variant__<encoder variant>``."""
VARIANT_KEYS = ("train_robots", "hidden", "data_fraction", "optimizer_steps", "epochs")
"""What a variant unit records of its encoder variant (from the encoder stage's unit metrics)."""
GOAL_PARAMS = ("goal_sequences", "goals_per_sequence", "goal_steps", "goal_transition_steps", "goal_window_steps")
ROLLOUT_FILE = "rollout.npz"
"""A tracking unit's executed ``qpos`` per feed on its ``reference.npz`` rows (the viewer reads it)."""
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
    goal_sequences: int = 4
    """Goal reaching: envs, each reaching its own sequence of goals (as many again hold random latents)."""
    goals_per_sequence: int = 3
    goal_steps: int = 150
    """Control steps each goal is prompted (3 s at 50 Hz), its transition included."""
    goal_transition_steps: int = 25
    """Control steps of the on-sphere interpolation into the next goal (0.5 s)."""
    goal_window_steps: int = 50
    """Last control steps of each goal scored against the goal pose (the last second)."""
    tracking_max_steps: int = 0
    """Tracking (and the variant units): score at most this many control steps (50 Hz) of each
    clip, 0 for the whole clip; a CPU budget for long clips, stated in the report's tables."""
    threads: int = 1


class EvaluateStage(Stage):
    name = "evaluate"
    Params = EvaluateParams
    inputs = ("ingest", "retarget", "align", "label", "encoder", "tracker")
    libraries = ("numpy", "torch", "mujoco", "mjlab", "mujoco-warp", "warp-lang", "rsl-rl-lib")
    description = "closed-loop tracking (4 latent feeds), goal reaching and reward prompting with the trackers, decoding probe, report"
    unit_scoped_params = ("modes", "tracking_max_steps", *GOAL_PARAMS)
    """The goal parameters reach only the goal units, ``tracking_max_steps`` the tracking and
    variant units, through their fingerprints."""

    def validate(self, ctx: StageContext) -> None:
        p: EvaluateParams = ctx.params
        bad = sorted(set(p.modes) - set(MODES))
        if bad or not p.modes:
            raise ConfigError(f"evaluate.modes {list(p.modes)}: choose from {list(MODES)}")
        if p.hold_steps < 2 or p.probe_epochs < 1 or p.tracking_max_steps < 0:
            raise ConfigError(
                "evaluate.hold_steps >= 2, evaluate.probe_epochs >= 1 and evaluate.tracking_max_steps >= 0 needed; "
                f"got {p.hold_steps}, {p.probe_epochs}, {p.tracking_max_steps}"
            )
        if GOAL in p.modes:
            if p.goal_sequences < 1 or p.goals_per_sequence < 1:
                raise ConfigError(
                    f"evaluate.goal_sequences and evaluate.goals_per_sequence must be >= 1; "
                    f"got {p.goal_sequences}, {p.goals_per_sequence}"
                )
            _goal_schedule(p)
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
                modes = [m for m in POLICY_MODES if m in p.modes]
                if tracker.split("__")[1] != "latent":
                    modes = [TRACKING] if TRACKING in modes else []  # the others need the latent-conditioned policy
                for mode in modes:
                    mode_reads = {**reads, "tracker": (tracker,)}
                    if mode == VARIANTS:
                        specs += [
                            UnitSpec(
                                f"{tracker}__{VARIANT_UNIT}__{variant}",
                                reads={**mode_reads, "encoder": (variant,)},
                                fingerprint={"tracking_max_steps": p.tracking_max_steps},
                                labels={"robot": robot, "tracker": tracker, "mode": mode, "variant": variant},
                            )
                            for variant in closed_loop_variants(ctx.input("encoder"), robot)
                        ]
                        continue
                    if mode == REWARD:  # the source side prompts from G1's states
                        mode_reads["retarget"] = tuple(
                            sorted({*reads["retarget"], *(unit_name(c, "g1") for c in clips)})
                        )
                    specs.append(
                        UnitSpec(
                            f"{tracker}__{mode}",
                            reads=mode_reads,
                            fingerprint=_mode_fingerprint(p, mode),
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
        elif unit.labels["mode"] == GOAL:
            metrics = _goal(ctx, unit.labels["robot"], unit.labels["tracker"], out_dir)
        else:
            metrics = _tracking(ctx, unit.labels["robot"], unit.labels["tracker"], out_dir, unit.labels.get("variant"))
        metrics["skipped_clips"] = skipped_clips(ctx)
        (out_dir / "metrics.json").write_text(json.dumps(metrics, sort_keys=True, indent=1, allow_nan=True) + "\n")
        return _finite(metrics)

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping:
        from crossbfm.evaluate.report import write_learning_curves, write_report

        rows = {name: dict(record.metrics) for name, record in units.items()}
        write_learning_curves(ctx.input("tracker"), out_dir / "learning_curves.png")
        encoder = ctx.input("encoder")
        not_causal = [n for n in encoder.unit_names if not encoder.unit(n)["metrics"]["causal"]]
        return write_report(rows, out_dir, not_causal_variants=not_causal if VARIANTS in ctx.params.modes else ())


def _mode_fingerprint(p: EvaluateParams, mode: str) -> dict:
    """The unit-scoped parameters a mode's units depend on."""
    if mode == GOAL:
        return {"goal": {k: getattr(p, k) for k in GOAL_PARAMS}}
    return {"tracking_max_steps": p.tracking_max_steps} if mode == TRACKING else {}


def closed_loop_variants(encoder: StageEntry, robot: str) -> list[str]:
    """The encoder variants (other than ``unified``, which the tracking unit already feeds) whose
    streaming ẑ drives ``robot``'s latent-conditioned tracker: causal ones that score the robot; a
    variant that holds robots out (leave one robot out) only on its held-out robots."""
    chosen = []
    for name in encoder.unit_names:
        m = encoder.unit(name)["metrics"]
        if name == ENCODER_VARIANT or not m["causal"] or robot not in m["eval_robots"]:
            continue
        held_out = set(m["eval_robots"]) - set(m["train_robots"])
        if not held_out or robot in held_out:
            chosen.append(name)
    return chosen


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


def _tracking(ctx: StageContext, robot_name: str, tracker: str, out_dir: Path, variant: str | None = None) -> dict:
    """Roll ``tracker`` out on every clip per feed: the joint-conditioned one on its reference; the
    latent-conditioned one on :func:`_latent_feeds`, or, for an encoder ``variant``, on that
    variant's ẑ alone (feed ``encoder``)."""
    from crossbfm.evaluate.rollout import TrackerRollout, summarise
    from crossbfm.release.motion_npz import write_npz
    from crossbfm.robots import compile_robot
    from crossbfm.stages.retarget import recorded_robot
    from crossbfm.stages.tracker import build_references, resolve_device, variant_encoder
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
        if rollout.conditioning == "joint":
            feeds = {"reference": None}
        elif variant is None:
            feeds = _latent_feeds(ctx, robot, references, clips, p.seed)
        else:
            feeds = {"encoder": _inferred_latents(ctx, variant_encoder(ctx, variant), robot, clips)}
        oracle = rollout.latent_table.clone()
        result: dict = {"robot": robot_name, "tracker": tracker, "conditioning": rollout.conditioning, "feeds": {}}
        executed = {}
        for feed, table in feeds.items():
            if table is not None:
                rollout.latent_table[:] = table
            run = rollout.run(p.tracking_max_steps)
            rollout.latent_table[:] = oracle
            result["feeds"][feed] = {split: summarise(run.clips, list(names)) for split, names in splits.items()}
            result["feeds"][feed]["per_clip"] = [r.__dict__ for r in run.clips]
            executed[f"qpos_{feed}"] = run.qpos
    finally:
        rollout.close()
    write_npz(out_dir / ROLLOUT_FILE, executed)
    tracker_metrics = json.loads((tracker_entry.unit_dir(tracker) / "metrics.json").read_text())
    result["budget"] = tracker_metrics["budget"]
    result["max_steps_per_clip"] = p.tracking_max_steps or None
    if variant is not None:
        trained = ctx.input("encoder").unit(variant)["metrics"]
        result["encoder_variant"] = {"name": variant, **{k: trained[k] for k in VARIANT_KEYS}}
    return result


def _latent_feeds(ctx: StageContext, robot, references, clips: Sequence[str], seed: int) -> dict:
    """``feed -> (N, 256)`` latent table over the evaluation corpus rows (clips in order)."""
    from functools import partial

    import numpy as np
    import torch

    from crossbfm.evaluate.probe import random_latents
    from crossbfm.stages.tracker import unified_encoder

    oracle = np.concatenate([r.latent for r in references])
    held = random_latents(len(references), seed=seed)
    held_rows = np.concatenate([np.repeat(held[i : i + 1], r.num_frames, axis=0) for i, r in enumerate(references)])
    shuffled = oracle[np.random.default_rng(seed).permutation(len(oracle))]
    as_tensor = partial(torch.as_tensor, dtype=torch.float32)
    return {
        "oracle": as_tensor(oracle),
        "encoder": _inferred_latents(ctx, unified_encoder(ctx), robot, clips),
        "random_held": as_tensor(held_rows),
        "random_shuffled": as_tensor(shuffled),
    }


def _inferred_latents(ctx: StageContext, encoder, robot, clips: Sequence[str]):
    """``(N, 256)`` the robot's streaming causal ẑ of ``encoder`` (model, context frames) over the
    evaluation corpus rows: each clip encoded at the ingest frame rate, resampled to 50 Hz."""
    import numpy as np
    import torch

    from crossbfm.datasets.reference_motion import resample_latent
    from crossbfm.stages.encoder import read_split
    from crossbfm.stages.tracker import encode_clip
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    _, _, fps = read_split(ctx.input("ingest").file("catalog.json"))
    inferred = [
        resample_latent(
            encode_clip(ctx, encoder, clip, robot.name), fps, CONTROL_RATE_HZ, f"clip {clip!r} robot {robot.name!r} ẑ"
        )
        for clip in clips
    ]
    return torch.as_tensor(np.concatenate(inferred), dtype=torch.float32)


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
    from crossbfm.evaluate.reward_suite import TASKS, applicable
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

    target_features, g1_features = features(robot_name), features("g1")
    robot_arms = target_features.arm_tip_heights_m
    bands = None if robot_arms is None else transport_bands(g1_features.arm_tip_heights_m, robot_arms)
    encoder = unified_encoder(ctx)
    target_latents = np.concatenate([encode_clip(ctx, encoder, c, robot_name) for c in clips])
    source_latents = np.concatenate([read_latent_labels(ctx.input("label").unit_dir(c) / LABELS_FILE) for c in clips])
    target = reward_prompts(target_latents, target_features, bands)
    source = reward_prompts(source_latents, g1_features, G1_ARM_BANDS)
    corpus = out_dir / "reference.npz"
    write_corpus(corpus, build_references(ctx, robot, clips[:1]))  # the start pose: the first train clip's first frame
    not_applicable = [t.name for t in TASKS if not applicable(t, target_features)]
    tasks = [t for t in target if target[t] is not None and source.get(t) is not None]
    if not tasks:
        reward = {
            "tasks": {},
            "not_prompted": sorted(set(target) - set(not_applicable)),
            "not_applicable": not_applicable,
        }
        return {"robot": robot_name, "tracker": tracker, "reward": reward}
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
    result["not_prompted"] = sorted(set(result["not_prompted"]) - set(not_applicable))  # no cached frame rewarded
    result["not_applicable"] = not_applicable  # the robot lacks the key bodies the task reads: not scored
    if bands is not None:
        (out_dir / "bands.md").write_text(bands_table({robot_name: bands}) + "\n")
    budget = json.loads((ctx.input("tracker").unit_dir(tracker) / "metrics.json").read_text())["budget"]
    return {"robot": robot_name, "tracker": tracker, "reward": result, "budget": budget}


def _goal_schedule(p: EvaluateParams):
    from crossbfm.evaluate.goal import GoalSchedule

    try:
        return GoalSchedule(p.goal_steps, p.goal_transition_steps, p.goal_window_steps)
    except ConfigError as error:
        raise ConfigError(f"evaluate.goal_steps / goal_transition_steps / goal_window_steps: {error}") from None


def _goal(ctx: StageContext, robot_name: str, tracker: str, out_dir: Path) -> dict:
    """Goal reaching from standing: per env a sequence of validation goal poses, each prompted by the
    robot's encoder on the window ending at it; as many envs again with random latents (baseline)."""
    import numpy as np

    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.encoder.streaming import encode_sequence
    from crossbfm.evaluate.goal import (
        draw_goals,
        goal_errors,
        latent_schedule,
        peak_joint_accelerations,
        standing_reference,
    )
    from crossbfm.evaluate.probe import random_latents
    from crossbfm.evaluate.rollout import TrackerRollout
    from crossbfm.robots import compile_robot
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.retarget import MOTION_FILE
    from crossbfm.stages.tracker import resolve_device, unified_encoder
    from crossbfm.tracker.corpus import write_corpus
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    p: EvaluateParams = ctx.params
    schedule = _goal_schedule(p)
    robot = compile_robot(robot_name)
    clips = _split(ctx)["validation"]
    retarget = ctx.input("retarget")
    motions = [read_robot_motion(retarget.unit_dir(unit_name(c, robot_name)) / MOTION_FILE) for c in clips]
    model, window = unified_encoder(ctx)
    sequences, per_sequence = p.goal_sequences, p.goals_per_sequence
    drawn = draw_goals([m.num_frames for m in motions], window - 1, sequences * per_sequence, p.seed)
    canonical = {
        c: read_canonical(ctx.input("align").unit_dir(unit_name(clips[c], robot_name)) / CANONICAL_FILE)
        for c in sorted({c for c, _ in drawn})
    }
    windows = [canonical[c][f - window + 1 : f + 1] for c, f in drawn]  # the window ending at the goal pose
    goal_latents = np.stack([encode_sequence(model, w, context_frames=window)[-1] for w in windows])
    goal_latents = goal_latents.reshape(sequences, per_sequence, -1)
    goal_joints = np.stack([motions[c].joint_pos_rad[f] for c, f in drawn]).reshape(sequences, per_sequence, -1)
    feeds = {
        "encoder": goal_latents,
        "random": random_latents(sequences * per_sequence, seed=p.seed).reshape(goal_latents.shape),
    }
    plan = np.stack([latent_schedule(goals, schedule) for feed in feeds.values() for goals in feed])
    steps = schedule.total_steps(per_sequence)
    corpus = out_dir / "standing.npz"
    write_corpus(corpus, [standing_reference(robot, goal_latents[0, 0])])
    rollout = TrackerRollout(
        robot,
        ctx.input("tracker").unit_dir(tracker) / "policy.pt",
        corpus,
        device=resolve_device(p.device),
        num_envs=len(plan),
        prompting=True,
        episode_steps=steps,
    )
    try:
        held = rollout.hold(plan, steps)
    finally:
        rollout.close()
    standing = robot.standing_qpos[robot.joint_qpos_adr]
    result: dict = {"feeds": {}}
    for index, feed in enumerate(feeds):
        goals, transitions = [], []
        for s in range(sequences):
            env = index * sequences + s
            errors = goal_errors(held.joint_pos[env], goal_joints[s], schedule, int(held.fell_at[env]))
            peaks = peak_joint_accelerations(
                held.joint_vel[env], schedule, per_sequence, 1.0 / CONTROL_RATE_HZ, int(held.fell_at[env])
            )
            for k, error in enumerate(errors):
                clip, frame = drawn[s * per_sequence + k]
                goals.append(
                    {"sequence": s, "goal": k, "clip": clips[clip], "frame": frame, "joint_mae_rad": float(error)}
                )
            transitions += [
                {"sequence": s, "goal": k + 1, "peak_joint_acc_rad_s2": float(v)} for k, v in enumerate(peaks)
            ]
        maes = np.array([g["joint_mae_rad"] for g in goals])
        peaks = np.array([t["peak_joint_acc_rad_s2"] for t in transitions])
        fell = held.fell_at[index * sequences : (index + 1) * sequences] < steps
        result["feeds"][feed] = {
            "joint_mae_rad": float(np.nanmean(maes)) if np.isfinite(maes).any() else None,
            "scored_goals": int(np.isfinite(maes).sum()),
            "fall_rate": float(fell.mean()),
            "falls": int(fell.sum()),
            "peak_joint_acc_rad_s2": float(np.nanmax(peaks)) if np.isfinite(peaks).any() else None,
            "mean_peak_joint_acc_rad_s2": float(np.nanmean(peaks)) if np.isfinite(peaks).any() else None,
            "goals": goals,
            "transitions": transitions,
        }
    result.update(
        num_goals=sequences * per_sequence,
        sequences=sequences,
        goal_steps=schedule.goal_steps,
        transition_steps=schedule.transition_steps,
        window_steps=schedule.window_steps,
        standing_joint_mae_rad=float(np.abs(goal_joints - standing).mean()),
    )
    budget = json.loads((ctx.input("tracker").unit_dir(tracker) / "metrics.json").read_text())["budget"]
    return {"robot": robot_name, "tracker": tracker, "goal": result, "budget": budget}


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


PER_ITEM_KEYS = ("per_clip", "goals", "transitions")
"""Per-clip / per-goal lists: in the unit's ``metrics.json``, not in the manifest."""


def _finite(value):
    """Metrics for the manifest (canonical JSON allows no NaN): NaN becomes None."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items() if k not in PER_ITEM_KEYS}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value

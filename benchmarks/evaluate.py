"""Evaluate benchmark: evaluation rollout env-steps/s and the time of all 41 target-side reward prompts.

    python benchmarks/evaluate.py [--robot g1] [--device cpu|cuda] [--hold-envs 8] [--hold-steps 100] [--json FILE]

Each figure is shown next to its peer, measured in the same run on the same device and threads:

* rollouts: :class:`crossbfm.evaluate.rollout.TrackerRollout` as the evaluate stage runs it
  (randomisation off, the policy in the loop, metrics and the executed ``qpos`` recorded), in
  tracking (:meth:`~crossbfm.evaluate.rollout.TrackerRollout.run`: one env per train clip, to each
  clip's end or fall) and in prompting (:meth:`~crossbfm.evaluate.rollout.TrackerRollout.hold`:
  ``--hold-envs`` envs following a goal-reaching latent schedule for ``--hold-steps`` steps), each
  beside the bare env (the same env object stepped with zero actions, no policy, nothing
  recorded) for as many steps. env-steps/s counts every env of every loop step;
* reward prompts: the robot's encoder over its cached train corpus once, then the 41 tasks' prompts
  from those latents (:func:`crossbfm.evaluate.prompts.reward_prompts`, what the stage does) beside
  the naive way, re-encoding the corpus for every task; both give the same prompts (checked).

Inputs are built here: the pipeline's ingest -> encoder on a ``--duration-s`` synthetic corpus (a
one-epoch encoder of the default width: its speed, not its quality, matters) in ``--workspace``
(cached there, else a temp dir), and a tracker trained for ``--iterations`` PPO iterations (an
untrained policy falls early, so tracking rollouts end sooner than a trained one's would).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_env_arguments, figure_table, finish  # noqa: E402
from tracker import FB_STEPS, Stepper, configure_runtime, ppo_iterations, reference_corpora  # noqa: E402

CORPUS_DURATION_S = 60.0
"""Synthetic motion of the benchmark corpus [s] (the pipeline default is 630)."""


def _timed(function, *args, **kwargs):
    import torch

    start = time.perf_counter()
    value = function(*args, **kwargs)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return value, time.perf_counter() - start


def prompt_timings(pipeline, robot: str, rounds: int) -> dict:
    """Median seconds of all target-side prompts: encode once vs re-encode per task."""
    import numpy as np

    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.encoder import encode_sequence, load_encoder
    from crossbfm.evaluate.bands import transport_bands
    from crossbfm.evaluate.features import RewardFeatures, motion_features
    from crossbfm.evaluate.prompts import reward_prompts
    from crossbfm.evaluate.reward_suite import TASKS
    from crossbfm.pipeline.stage import unit_name
    from crossbfm.stages.encoder import read_split

    train, _, _ = read_split(pipeline.entry("ingest").file("catalog.json"))
    retarget, align, encoder = pipeline.entry("retarget"), pipeline.entry("align"), pipeline.entry("encoder")
    model = load_encoder(encoder.unit_dir("unified") / "encoder.safetensors")
    context = int(encoder.params["context_frames"])

    def features(of: str) -> RewardFeatures:
        motions = [read_robot_motion(retarget.unit_dir(unit_name(c, of)) / "motion.mcap") for c in train]
        return RewardFeatures.concatenate([motion_features(m) for m in motions])

    target, g1 = features(robot), features("g1")
    bands = transport_bands(g1.arm_tip_heights_m, target.arm_tip_heights_m)
    frames = [read_canonical(align.unit_dir(unit_name(c, robot)) / "canonical.mcap") for c in train]

    def encode_corpus():
        return np.concatenate([encode_sequence(model, f, context_frames=context) for f in frames])

    def once():
        return reward_prompts(encode_corpus(), target, bands)

    def per_task():
        prompts = {}
        for task in TASKS:
            prompts |= reward_prompts(encode_corpus(), target, bands, tasks=(task,))
        return prompts

    figures = {"once": [], "per_task": [], "encode": []}
    for _ in range(rounds):
        ours, seconds = _timed(once)
        figures["once"].append(seconds)
        naive, seconds = _timed(per_task)
        figures["per_task"].append(seconds)
        figures["encode"].append(_timed(encode_corpus)[1])
    same = ours.keys() == naive.keys() and all(
        (ours[t] is None and naive[t] is None) or np.array_equal(ours[t], naive[t]) for t in ours
    )
    if not same:
        raise SystemExit("encode-once and per-task prompts differ: the benchmark's peers do not compute the same thing")
    return {
        "robot": robot,
        "tasks": len(TASKS),
        "prompted": sum(v is not None for v in ours.values()),
        "corpus_frames": int(sum(len(f) for f in frames)),
        "clips": len(train),
        "once_s": statistics.median(figures["once"]),
        "per_task_s": statistics.median(figures["per_task"]),
        "encode_s": statistics.median(figures["encode"]),
        "rounds": figures,
    }


def rollout_timings(
    corpus: Path, robot_name: str, policy_file: Path, *, device: str, hold_envs: int, hold_steps: int
) -> dict:
    """env-steps/s of the evaluation rollouts over ``corpus`` beside the bare env, tracking and prompting."""
    import numpy as np

    from crossbfm.evaluate.goal import GoalSchedule, latent_schedule
    from crossbfm.evaluate.probe import random_latents
    from crossbfm.evaluate.rollout import TrackerRollout
    from crossbfm.robots import compile_robot

    robot = compile_robot(robot_name)
    figures = {}

    tracking = TrackerRollout(robot, policy_file, corpus, device=device)
    try:
        run, seconds = _timed(tracking.run)
        loop_steps = max(r.steps + int(r.fell) for r in run.clips)
        bare = Stepper(tracking.env, "zero", 0)
        bare_rate = bare.run(loop_steps)
        figures["tracking"] = {
            "envs": tracking.env.num_envs,
            "loop_steps": loop_steps,
            "scored_steps": sum(r.steps for r in run.clips),
            "fell": sum(r.fell for r in run.clips),
            "env_steps_per_s": tracking.env.num_envs * loop_steps / seconds,
            "bare_env_steps_per_s": bare_rate,
        }
    finally:
        tracking.close()

    schedule = GoalSchedule(goal_steps=hold_steps // 2, transition_steps=min(10, hold_steps // 4), window_steps=1)
    goals = random_latents(2 * hold_envs, seed=0).reshape(hold_envs, 2, -1)
    plan = np.stack([latent_schedule(g, schedule) for g in goals])
    steps = plan.shape[1]
    holding = TrackerRollout(
        robot, policy_file, corpus, device=device, num_envs=hold_envs, prompting=True, episode_steps=steps
    )
    try:
        held, seconds = _timed(holding.hold, plan, steps)
        bare = Stepper(holding.env, "zero", 0)
        bare_rate = bare.run(steps)
        figures["prompting"] = {
            "envs": hold_envs,
            "loop_steps": steps,
            "fell": int((held.fell_at < steps).sum()),
            "env_steps_per_s": hold_envs * steps / seconds,
            "bare_env_steps_per_s": bare_rate,
        }
    finally:
        holding.close()
    return figures


def _print_table(f: dict) -> None:
    from rich.console import Console

    runtime = f["runtime"]
    table = figure_table(
        f"evaluate, {f['robot']} on {runtime['device_name']}, {runtime['torch_threads']} torch thread(s)",
        ("measure", "ours", "peer", "peer", "ours / peer"),
    )
    for mode, what in (("tracking", "tracking run (1 env per clip)"), ("prompting", "prompt hold (goal schedule)")):
        r = f["rollouts"][mode]
        table.add_row(
            f"{what}: env-steps/s, {r['envs']} envs x {r['loop_steps']} steps",
            f"{r['env_steps_per_s']:.0f}",
            "bare env, zero actions",
            f"{r['bare_env_steps_per_s']:.0f}",
            f"{r['env_steps_per_s'] / r['bare_env_steps_per_s']:.2f}",
        )
    p = f["prompts"]
    table.add_row(
        f"{p['tasks']} target-side prompts, seconds ({p['prompted']} prompted)",
        f"{p['once_s']:.2f} (encode once: {p['encode_s']:.2f})",
        "re-encode per task",
        f"{p['per_task_s']:.2f}",
        f"{p['once_s'] / p['per_task_s']:.3f}",
    )
    Console(width=170).print(table)
    b = f["budget"]
    print(
        f"budget: tracker {b['iterations']} PPO iteration(s) x {b['ppo_envs']} envs (untrained: tracking rollouts end at "
        f"falls, {f['rollouts']['tracking']['fell']} of {f['rollouts']['tracking']['envs']} clips); prompts over "
        f"{p['corpus_frames']} frames ({p['clips']} train clips, synthetic {b['duration_s']:.0f} s corpus, 1-epoch encoder "
        f"of the default width), median of {b['rounds']} rounds; total {f['wall_s']:.0f} s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="g1")
    add_env_arguments(parser, CORPUS_DURATION_S)
    parser.add_argument("--iterations", type=int, default=1, help="PPO iterations of the benchmark's tracker")
    parser.add_argument("--ppo-envs", type=int, default=8)
    parser.add_argument("--hold-envs", type=int, default=8)
    parser.add_argument("--hold-steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the prompt timing (median)")
    args = parser.parse_args(argv)

    started = time.perf_counter()
    runtime = configure_runtime(args.device, args.threads, args.warp_cache)
    from crossbfm.pipeline.api import open_pipeline
    from crossbfm.robots import compile_robot
    from crossbfm.tracker.corpus import write_corpus

    with tempfile.TemporaryDirectory(prefix="crossbfm-evaluate-bench-") as tmp:
        tmp = Path(tmp)
        workspace = args.workspace or tmp / "workspace"
        # ingest -> label shared with benchmarks/tracker.py's corpus, then the encoder on top
        references = reference_corpora(workspace, [args.robot], duration_s=args.duration_s, fb_steps=FB_STEPS)
        overrides = {
            "ingest.duration_s": args.duration_s,
            "retarget.robots": list(dict.fromkeys(("g1", args.robot))),
            "label.fb_steps": FB_STEPS,
            "encoder.epochs": 1,
            "encoder.threads": args.threads,
        }
        pipeline = open_pipeline(workspace, overrides=overrides)
        pipeline.run(until="encoder")
        corpus = tmp / "train_corpus.npz"
        write_corpus(corpus, references[args.robot])
        robot = compile_robot(args.robot)
        ppo_iterations(
            robot, corpus, num_envs=args.ppo_envs, iterations=args.iterations, device=args.device, out_dir=tmp / "ppo"
        )
        figures = {
            "prompts": prompt_timings(pipeline, args.robot, args.rounds),
            "rollouts": rollout_timings(
                corpus,
                args.robot,
                tmp / "ppo" / "policy.pt",
                device=args.device,
                hold_envs=args.hold_envs,
                hold_steps=args.hold_steps,
            ),
        }
    figures.update(
        robot=args.robot,
        runtime=runtime,
        budget={
            "iterations": args.iterations,
            "ppo_envs": args.ppo_envs,
            "duration_s": args.duration_s,
            "rounds": args.rounds,
            "hold_envs": args.hold_envs,
            "hold_steps": args.hold_steps,
        },
    )
    return finish(figures, started, _print_table, args.json)


if __name__ == "__main__":
    raise SystemExit(main())

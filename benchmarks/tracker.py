"""Tracker benchmark: env-steps/s of the latent-conditioned G1 task beside mjlab's stock G1 tracking task.

    python benchmarks/tracker.py [--num-envs 64] [--steps 20] [--device cpu|cuda] [--json FILE]

Each figure is shown next to its peer, measured in the same run on the same device and threads:

* env-steps/s: this toolkit's latent-conditioned tracking env on the G1
  (:func:`crossbfm.tracker.train.build_env`, domain randomisation on) vs mjlab's stock
  ``Mjlab-Tracking-Flat-Unitree-G1`` (``unitree_g1_flat_tracking_env_cfg``, mjlab's own ``g1.xml``),
  both wrapped for rsl-rl at ``--num-envs``, stepped with the same actions (zeros by default) for
  ``--warmup`` steps, then ``--rounds`` alternating rounds of ``--steps`` steps each; the median
  round counts (the two envs take turns, so load from other processes hits both alike); episode
  ends per 1000 env-steps are shown beside it, as resets cost time;
* PPO update share: ``--iterations`` real PPO iterations of the latent G1 tracker through
  :func:`crossbfm.tracker.train.train_tracker` (24 steps per env, 5 epochs x 4 mini-batches), the
  share of each iteration's wall time spent in ``alg.update()``, averaged over all but the first
  iteration (it carries one-off costs; every iteration's share is listed).

Inputs are built here, nothing outside is read: the pipeline's ingest -> retarget -> label on a
short synthetic corpus (``--duration-s`` of motion, fb-offline with ``--fb-steps``) in
``--workspace`` (cached there, else a temp dir), and the G1 reference corpus from its train clips
(:func:`reference_corpora`, also used by ``scripts/gpu_tracker.py``). The stock env's motion file
holds the same root and joint trajectories, its bodies from MuJoCo FK of mjlab's G1 model
(:func:`write_stock_motion`; the two G1 models share their kinematic tree, so its arrays equal our
corpus's; they differ in collision geometry: ours collides with meshes, mjlab's with capsules). On CPU, torch and OpenMP run ``--threads`` threads (default 1, the
fastest for mjlab there); warp's kernel cache is ``--warp-cache`` (default ``$WARP_CACHE_PATH`` or
``~/.cache/crossbfm/warp``), so kernels compile once.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_env_arguments, figure_table, finish  # noqa: E402

DEFAULT_WARP_CACHE = Path.home() / ".cache" / "crossbfm" / "warp"
TARGET_RATIO = 0.9
"""Ours / stock env-steps/s to aim for."""
CORPUS_DURATION_S = 60.0
"""Synthetic motion behind the reference corpus [s] (the pipeline default is 630)."""
FB_STEPS = 200
"""fb-offline steps of the label stage: the latents only have to be the pipeline's own, not good."""


def configure_runtime(device: str, threads: int, warp_cache: Path | None) -> dict:
    """Threads and the warp kernel cache, set before torch, numpy and warp load; return them.

    On CPU, ``OMP_NUM_THREADS`` and torch's intra-op threads are ``threads``; on CUDA they are left
    as they are. Warp logs warnings only (a first run compiles its kernels into the cache
    silently: minutes on CPU). Call first thing in a script's ``main``.
    """
    cache = warp_cache or Path(os.environ.get("WARP_CACHE_PATH") or DEFAULT_WARP_CACHE)
    cache.mkdir(parents=True, exist_ok=True)
    os.environ["WARP_CACHE_PATH"] = str(cache)
    if device == "cpu":
        os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch
    import warp

    warp.config.log_level = warp.LOG_WARNING  # no line per kernel module loaded or compiled
    if device == "cpu":
        torch.set_num_threads(threads)
    elif not torch.cuda.is_available():
        raise SystemExit(f"--device {device}: torch sees no CUDA device (torch {torch.__version__})")
    return {
        "device": device,
        "device_name": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "warp_cache": str(cache),
    }


def reference_corpora(
    workspace: Path, robots: Sequence[str], *, duration_s: float, fb_steps: int, jobs: int = 1
) -> dict[str, list]:
    """``robot -> [ReferenceMotion]`` at the tracker's control rate, one per train clip, with the
    G1 z* labels as latent: the pipeline's ingest -> retarget -> label on a synthetic corpus of
    ``duration_s`` seconds in ``workspace`` (content-hashed: a rerun reuses it), then each clip
    resampled as the tracker stage does. ``jobs`` > 1 needs the caller under ``__main__``."""
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.reference_motion import resample_motion
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.pipeline.api import open_pipeline
    from crossbfm.pipeline.stage import unit_name
    from crossbfm.robots import compile_robot
    from crossbfm.stages.encoder import read_split
    from crossbfm.stages.label import LABELS_FILE
    from crossbfm.stages.retarget import MOTION_FILE
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    retargeted = list(dict.fromkeys(("g1", *robots)))  # the labels are the G1's
    overrides = {"ingest.duration_s": duration_s, "retarget.robots": retargeted, "label.fb_steps": fb_steps}
    pipeline = open_pipeline(workspace, overrides=overrides)
    pipeline.run(until="label", jobs=jobs)
    train, _, _ = read_split(pipeline.entry("ingest").file("catalog.json"))
    retarget, label = pipeline.entry("retarget"), pipeline.entry("label")
    corpora = {}
    for name in robots:
        robot = compile_robot(name)
        references = []
        for clip in train:
            motion_path = retarget.unit_dir(unit_name(clip, name)) / MOTION_FILE
            latent = read_latent_labels(label.unit_dir(clip) / LABELS_FILE)
            motion = read_robot_motion(motion_path)
            references.append(resample_motion(robot, motion, latent, rate_hz=CONTROL_RATE_HZ, where=str(motion_path)))
        corpora[name] = references
    return corpora


def write_stock_motion(references: Sequence, path: Path) -> int:
    """mjlab's motion file for its own G1 (``g1.xml``): our G1 references' root and joint
    trajectories (matched by joint name), clips back to back, bodies by MuJoCo FK of mjlab's
    model. Returns the frame count."""
    import numpy as np
    from mjlab.asset_zoo.robots import get_g1_robot_cfg
    from mjlab.entity import Entity

    from crossbfm.robots.kinematics import body_trajectories_w

    model = Entity(get_g1_robot_cfg()).spec.compile()
    joints = [model.joint(j) for j in range(model.njnt) if model.jnt_type[j] != 0]  # 0: free
    qpos, qvel = [], []
    for ref in references:
        column = {name: k for k, name in enumerate(ref.joint_names)}
        missing = sorted({j.name for j in joints} - set(column))
        if missing:
            raise SystemExit(f"clip {ref.clip!r}: mjlab's G1 joints {missing} are not in our G1 reference")
        q, v = np.zeros((ref.num_frames, model.nq)), np.zeros((ref.num_frames, model.nv))
        q[:, :7], v[:, :6] = ref.qpos[:, :7], ref.qvel[:, :6]
        for joint in joints:
            q[:, model.jnt_qposadr[joint.id]] = ref.joint_pos[:, column[joint.name]]
            v[:, model.jnt_dofadr[joint.id]] = ref.joint_vel[:, column[joint.name]]
        qpos.append(q)
        qvel.append(v)
    qpos, qvel = np.concatenate(qpos), np.concatenate(qvel)
    bodies = body_trajectories_w(model, qpos, qvel, where=str(path))
    arrays = {
        "fps": np.array([references[0].rate_hz]),
        "joint_pos": qpos[:, 7:],
        "joint_vel": qvel[:, 6:],
        "body_pos_w": bodies.body_pos_w,
        "body_quat_w": bodies.body_quat_w,
        "body_lin_vel_w": bodies.body_lin_vel_w,
        "body_ang_vel_w": bodies.body_ang_vel_w,
    }
    np.savez(path, **{k: v.astype(np.float32) if k != "fps" else v for k, v in arrays.items()})
    return len(qpos)


def stock_env(motion_file: Path, *, num_envs: int, seed: int, device: str):
    """mjlab's ``Mjlab-Tracking-Flat-Unitree-G1`` training env on ``motion_file``, wrapped for rsl-rl."""
    from mjlab.envs import ManagerBasedRlEnv
    from mjlab.rl import RslRlVecEnvWrapper
    from mjlab.tasks.tracking.config.g1.env_cfgs import unitree_g1_flat_tracking_env_cfg

    cfg = unitree_g1_flat_tracking_env_cfg()
    cfg.commands["motion"].motion_file = str(motion_file)
    cfg.scene.num_envs = num_envs
    cfg.seed = seed
    with contextlib.redirect_stdout(io.StringIO()):  # mjlab's manager tables
        return RslRlVecEnvWrapper(ManagerBasedRlEnv(cfg=cfg, device=device))


class Stepper:
    """An env with fixed actions; :meth:`run` steps it and returns env-steps/s (episode ends
    are counted in :attr:`resets`: a reset costs time, so both envs' rates are shown with them)."""

    def __init__(self, env, actions: str, seed: int) -> None:
        import torch

        self.env = env
        shape = (env.num_envs, env.num_actions)
        generator = torch.Generator(device=env.device).manual_seed(seed)
        self.actions = (
            torch.zeros(shape, device=env.device)
            if actions == "zero"
            else torch.empty(shape, device=env.device).uniform_(-1.0, 1.0, generator=generator)
        )
        self.resets = 0
        self.steps = 0

    def run(self, steps: int) -> float:
        import torch

        sync = torch.cuda.synchronize if str(self.env.device).startswith("cuda") else (lambda: None)
        sync()
        start = time.perf_counter()
        with torch.inference_mode():
            for _ in range(steps):
                _, _, dones, _ = self.env.step(self.actions)
                self.resets += int(dones.sum())  # a sync on CUDA, in both envs alike
        sync()
        self.steps += steps * self.env.num_envs
        return steps * self.env.num_envs / (time.perf_counter() - start)


def ppo_iterations(robot, corpus_file: Path, *, num_envs: int, iterations: int, device: str, out_dir: Path) -> list:
    """``iterations`` PPO iterations of the latent tracker; the per-iteration records."""
    import torch

    from crossbfm.tracker.task import TaskConfig
    from crossbfm.tracker.train import TrainSettings, train_tracker

    settings = TrainSettings(num_envs=num_envs, iterations=iterations, device=device)
    with contextlib.redirect_stdout(io.StringIO()):  # mjlab's manager tables, rsl-rl's networks
        train_tracker(
            robot, "latent", corpus_file, settings, TaskConfig(), scratch_dir=None, out_dir=out_dir, progress=False
        )
    return torch.load(out_dir / "policy.pt", weights_only=False, map_location="cpu")["infos"]["crossbfm_history"]


def _print_table(f: dict) -> None:
    from rich.console import Console

    title = (
        f"tracker env, G1, {f['num_envs']} envs on {f['runtime']['device_name']}, "
        f"{f['runtime']['torch_threads']} torch thread(s), OMP_NUM_THREADS={f['runtime']['omp_num_threads']}"
    )
    table = figure_table(title, ("measure", "ours (latent, crossbfm G1)", "mjlab stock G1 tracking", "ratio"))
    ours, stock = f["ours"], f["stock"]
    table.add_row(
        "env-steps/s (median round)",
        f"{ours['env_steps_per_s']:.0f}",
        f"{stock['env_steps_per_s']:.0f}",
        f"{f['ratio']:.2f} (target >= {TARGET_RATIO})",
    )
    table.add_row(
        "  rounds",
        " ".join(f"{x:.0f}" for x in ours["rounds"]),
        " ".join(f"{x:.0f}" for x in stock["rounds"]),
        "",
    )
    table.add_row("env build s", f"{ours['build_s']:.1f}", f"{stock['build_s']:.1f}", "")
    table.add_row(
        "episode ends / 1000 env-steps",
        f"{1000 * ours['resets'] / ours['steps']:.1f}",
        f"{1000 * stock['resets'] / stock['steps']:.1f}",
        "",
    )
    table.add_row("observation dims", ours["obs_dims"], stock["obs_dims"], "")
    ppo = f["ppo"]
    shares = " ".join(f"{r['update_share']:.2f}" for r in ppo["history"])
    table.add_row(
        f"PPO update share (mean of it. {min(2, len(ppo['history']))}-{len(ppo['history'])})",
        f"{ppo['update_share']:.2f} (per it.: {shares})",
        "",
        "",
    )
    table.add_row("PPO env-steps/s (collect + update)", f"{ppo['env_steps_per_s']:.0f}", "", "")
    Console(width=160).print(table)
    b = f["budget"]
    print(
        f"budget: {b['warmup']} warm-up + {b['rounds']} x {b['steps']} steps per env per task ({b['actions']} actions); "
        f"PPO {b['iterations']} iterations x {b['ppo_steps_per_env']} steps x {f['num_envs']} envs; "
        f"corpus {f['corpus']['clips']} clips, {f['corpus']['frames']} frames at 50 Hz "
        f"(synthetic, {b['duration_s']:.0f} s, fb-offline {b['fb_steps']} steps); total {f['wall_s']:.0f} s"
    )


def _obs_dims(env) -> str:
    obs = env.get_observations()
    return ", ".join(f"{group} {tensor[0].numel()}" for group, tensor in obs.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20, help="steps per env in each timed round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps per env first")
    parser.add_argument("--actions", choices=("zero", "random"), default="zero")
    parser.add_argument("--iterations", type=int, default=3, help="PPO iterations for the update share")
    add_env_arguments(parser, CORPUS_DURATION_S)
    parser.add_argument("--fb-steps", type=int, default=FB_STEPS, help="fb-offline steps of the label stage")
    parser.add_argument("--jobs", type=int, default=1, help="pipeline worker processes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    started = time.perf_counter()
    runtime = configure_runtime(args.device, args.threads, args.warp_cache)
    from crossbfm.robots import compile_robot
    from crossbfm.tracker.corpus import write_corpus
    from crossbfm.tracker.task import TaskConfig
    from crossbfm.tracker.train import PPOConfig, build_env

    with tempfile.TemporaryDirectory(prefix="crossbfm-tracker-bench-") as tmp:
        tmp = Path(tmp)
        references = reference_corpora(
            args.workspace or tmp / "workspace",
            ["g1"],
            duration_s=args.duration_s,
            fb_steps=args.fb_steps,
            jobs=args.jobs,
        )["g1"]
        corpus = write_corpus(tmp / "corpus_g1.npz", references)
        write_stock_motion(references, tmp / "stock_g1_motion.npz")
        robot = compile_robot("g1")

        builders = {
            "ours": lambda: build_env(
                robot,
                "latent",
                tmp / "corpus_g1.npz",
                num_envs=args.num_envs,
                task=TaskConfig(),
                seed=args.seed,
                device=args.device,
            ),
            "stock": lambda: stock_env(
                tmp / "stock_g1_motion.npz", num_envs=args.num_envs, seed=args.seed, device=args.device
            ),
        }
        steppers, figures = {}, {}
        for name, build in builders.items():
            t0 = time.perf_counter()
            env = build()
            figures[name] = {"build_s": time.perf_counter() - t0, "obs_dims": _obs_dims(env), "rounds": []}
            steppers[name] = Stepper(env, args.actions, args.seed)
            steppers[name].run(args.warmup)
        for _ in range(args.rounds):
            for name, stepper in steppers.items():
                figures[name]["rounds"].append(stepper.run(args.steps))
        for name, stepper in steppers.items():
            figures[name]["env_steps_per_s"] = statistics.median(figures[name]["rounds"])
            figures[name].update(resets=stepper.resets, steps=stepper.steps)
            stepper.env.close()
        del steppers

        history = ppo_iterations(
            robot,
            tmp / "corpus_g1.npz",
            num_envs=args.num_envs,
            iterations=args.iterations,
            device=args.device,
            out_dir=tmp / "ppo",
        )
    timed = history[1:] or history  # the first iteration carries one-off costs
    figures["ppo"] = {
        "history": [{k: r[k] for k in ("iteration", "env_steps_per_s", "update_share", "kl")} for r in history],
        "update_share": statistics.mean(r["update_share"] for r in timed),
        "env_steps_per_s": statistics.mean(r["env_steps_per_s"] for r in timed),
    }
    figures.update(
        num_envs=args.num_envs,
        runtime=runtime,
        ratio=figures["ours"]["env_steps_per_s"] / figures["stock"]["env_steps_per_s"],
        corpus=corpus,
        budget={
            "warmup": args.warmup,
            "rounds": args.rounds,
            "steps": args.steps,
            "actions": args.actions,
            "iterations": args.iterations,
            "ppo_steps_per_env": PPOConfig().num_steps_per_env,
            "duration_s": args.duration_s,
            "fb_steps": args.fb_steps,
        },
    )
    return finish(figures, started, _print_table, args.json)


if __name__ == "__main__":
    raise SystemExit(main())

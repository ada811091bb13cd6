"""Closed-loop tracking rollouts of a trained tracker, in the same mjlab env it was trained in.

Evaluation turns randomisation and actor noise off (``TaskConfig(randomise=False)``), starts env
``c`` at frame 0 of clip ``c`` of an evaluation corpus (:mod:`crossbfm.tracker.corpus`) and runs
each clip to its end or to its first termination (a fall: BeyondMimic's root-height, root-tilt or
end-effector-height criteria). The latent the policy sees is the corpus's ``latent`` table, which
the caller sets per rollout (oracle labels, the robot's encoder output, random or shuffled).

Per clip it measures the joint MAE (rad, mean over joints and steps) and ``mpjpe_local`` (m, mean
over the robot's key bodies and steps of the distance between executed and reference key-body
positions, each in its own root frame), and whether the robot fell.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossbfm.errors import InputError
from crossbfm.robots.model import RobotModel


@dataclass(frozen=True)
class ClipResult:
    clip: str
    steps: int
    """Control steps recorded (the clip's length, or up to the fall)."""
    fell: bool
    joint_mae_rad: float
    mpjpe_local_m: float


@dataclass(frozen=True)
class TrackingRun:
    """What :meth:`TrackerRollout.run` gives: per-clip figures and the executed motion."""

    clips: list[ClipResult]
    qpos: np.ndarray
    """``(N, nq)`` float32 executed ``qpos`` (root at the env origin, ``wxyz``, joints) on the
    corpus row each step was compared with; ``NaN`` on rows no step was scored against (a clip's
    frame 0, as the reset already advances the command, its last frame, and after a fall)."""


@dataclass(frozen=True)
class HeldRollout:
    """States of ``E`` envs each holding one latent for ``T`` control steps (50 Hz)."""

    root_pos_w: np.ndarray
    """``(E, T, 3)`` [m]."""
    root_quat_w: np.ndarray
    """``(E, T, 4)`` ``wxyz``."""
    key_body_pos_w: np.ndarray
    """``(E, T, 8, 3)`` key-body points (with their offsets) [m], NaN where the robot has none."""
    fell_at: np.ndarray
    """``(E,)`` first step of a fall, or ``T`` where the robot never fell."""
    joint_pos: np.ndarray
    """``(E, T, n)`` joint positions [rad]."""
    joint_vel: np.ndarray
    """``(E, T, n)`` joint velocities [rad/s]."""


class TrackerRollout:
    """A trained tracker loaded into an evaluation env over ``corpus_file``.

    Tracking (:meth:`run`): one env per clip. Prompting (:meth:`hold`, with ``prompting=True``):
    ``num_envs`` envs starting at the first frame of the corpus, each holding a latent.
    """

    def __init__(
        self,
        robot: RobotModel,
        policy_file: Path,
        corpus_file: Path,
        *,
        device: str = "cpu",
        num_envs: int | None = None,
        prompting: bool = False,
        episode_steps: int | None = None,
    ) -> None:
        import torch

        from crossbfm.tracker.task import TaskConfig
        from crossbfm.tracker.train import PPOConfig, build_env, quiet_build, runner_cfg

        checkpoint = torch.load(policy_file, map_location=device, weights_only=False)
        identity = checkpoint["infos"]["crossbfm"]
        check_robot(identity, robot, policy_file)
        self.conditioning = identity["conditioning"]
        with np.load(corpus_file) as data:
            self.clips = [str(c) for c in data["clip_names"]]
            starts = data["clip_start"]
            lengths = np.diff(np.append(starts, len(data["joint_pos"])))
        self.lengths = lengths
        steps = episode_steps if episode_steps is not None else int(lengths.max())
        task = TaskConfig(
            **{**identity["task"], "randomise": False, "prompting": prompting, "episode_length_s": steps / 50.0 + 1.0}
        )
        self.robot = robot
        envs = num_envs if num_envs is not None else len(self.clips)
        self.env = build_env(robot, self.conditioning, corpus_file, num_envs=envs, task=task, seed=0, device=device)
        check_observations(identity, robot, self.env, policy_file)
        from mjlab.rl import MjlabOnPolicyRunner

        with quiet_build():
            runner = MjlabOnPolicyRunner(self.env, runner_cfg(PPOConfig(), 0), log_dir=None, device=device)
            runner.load(str(policy_file), map_location=device)
        self.policy = runner.get_inference_policy(device)
        self.device = device
        unwrapped = self.env.unwrapped
        self.command = unwrapped.command_manager.get_term("motion")
        self.command.cfg.reset_mode = "start"
        if num_envs is None:
            self.command.start_clip[:] = torch.arange(len(self.clips), device=device)
        self.robot_entity = unwrapped.scene["robot"]
        names = list(self.robot_entity.body_names)
        key_names = [robot.model.body(int(i)).name for i in robot.key_body_ids if i >= 0]
        self.key_bodies = torch.as_tensor([names.index(n) for n in key_names], device=device)
        self.root_body = names.index(robot.model.body(robot.root_body_id).name)

    @property
    def latent_table(self):
        """``(N, d)`` the latent of every corpus row; assign in place to change what the policy sees."""
        return self.command.latent_table

    def run(self, max_steps: int = 0) -> TrackingRun:
        """Every clip from its start to its end or its first fall. mjlab's reset already advances
        the command to frame 1; each step is scored against the frame its observation carried
        (as mjlab's rewards are), so frames ``1 .. L - 2`` of an ``L``-frame clip are scored;
        ``max_steps > 0`` stops each clip after that many scored steps (frames ``1 .. max_steps``)."""
        import torch

        env, command = self.env, self.command
        unwrapped = env.unwrapped
        n = len(self.clips)
        with torch.inference_mode():  # the env's buffers become inference tensors: reset inside it too
            obs, _ = env.reset()
            active = torch.ones(n, dtype=torch.bool, device=self.device)
            fell = torch.zeros(n, dtype=torch.bool, device=self.device)
            steps = torch.zeros(n, device=self.device)
            joint_error = torch.zeros(n, device=self.device)
            body_error = torch.zeros(n, device=self.device)
            lengths = torch.as_tensor(self.lengths, device=self.device)
            if max_steps > 0:
                lengths = lengths.clamp(max=max_steps + 2)
            executed = torch.full((len(command.latent_table), self.robot.model.nq), torch.nan, device=self.device)
            origins = unwrapped.scene.env_origins
            while active.any():
                obs, _, _, _ = env.step(self.policy(obs))
                terminated = unwrapped.termination_manager.terminated
                fell |= active & terminated
                active &= ~terminated
                # the step acted on (and mjlab's rewards score it against) the frame before the
                # command's advance: compare the robot with that row
                rows = command.time_steps - 1
                frame = command.time_steps - command.clip_start[command.clip_index]
                reference = command.motion
                data = self.robot_entity.data
                q_error = joint_mae(command.robot_joint_pos, reference.joint_pos[rows])
                p_error = mpjpe_local(
                    data.root_link_pos_w,
                    data.root_link_quat_w,
                    data.body_link_pos_w[:, self.key_bodies],
                    reference._body_pos_w[rows][:, self.root_body],
                    reference._body_quat_w[rows][:, self.root_body],
                    reference._body_pos_w[rows][:, self.key_bodies],
                )
                executed[rows[active]] = torch.cat(
                    [data.root_link_pos_w - origins, data.root_link_quat_w, data.joint_pos], dim=-1
                )[active]
                joint_error += torch.where(active, q_error, 0.0)
                body_error += torch.where(active, p_error, 0.0)
                steps += active.float()
                active &= frame < lengths - 1
        results = []
        for i, clip in enumerate(self.clips):
            count = max(float(steps[i]), 1.0)
            results.append(
                ClipResult(
                    clip, int(steps[i]), bool(fell[i]), float(joint_error[i]) / count, float(body_error[i]) / count
                )
            )
        return TrackingRun(results, executed.cpu().numpy().astype(np.float32))

    def hold(self, latents, steps: int) -> HeldRollout:
        """Each env holds ``latents[e]`` (``(E, d)``) for ``steps`` control steps from the first
        corpus frame, or follows a schedule ``latents[e, t]`` (``(E, steps, d)``: step ``t`` acts on
        the latent of step ``t``)."""
        import torch
        from mjlab.utils.lab_api.math import quat_apply

        env, command = self.env, self.command
        robot = self.robot
        latents = torch.as_tensor(latents, dtype=torch.float32, device=self.device)
        if latents.ndim == 2:
            latents = latents[:, None].expand(-1, steps, -1)
        if latents.shape[:2] != (env.num_envs, steps):
            raise InputError(f"hold: latents {tuple(latents.shape)} for {env.num_envs} envs x {steps} steps")
        command.held_latent = None
        with torch.inference_mode():
            obs, _ = env.reset()
            command.held_latent = latents[:, 0]
            obs = env.get_observations()
        names = list(self.robot_entity.body_names)
        present = [i for i in range(8) if robot.key_body_ids[i] >= 0]
        body_index = torch.as_tensor([names.index(robot.model.body(int(robot.key_body_ids[i])).name) for i in present])
        offsets = torch.as_tensor(robot.key_offsets_m[present], dtype=torch.float32, device=self.device)
        shape = (env.num_envs, steps)
        root_pos, root_quat = np.zeros((*shape, 3)), np.zeros((*shape, 4))
        keys = np.full((*shape, 8, 3), np.nan)
        joint_pos, joint_vel = np.zeros((*shape, len(robot.joint_names))), np.zeros((*shape, len(robot.joint_names)))
        fell_at = np.full(env.num_envs, steps)

        with torch.inference_mode():
            for t in range(steps):
                actions = self.policy(obs)
                command.held_latent = latents[:, min(t + 1, steps - 1)]  # what the next observation carries
                obs, _, _, _ = env.step(actions)
                terminated = env.unwrapped.termination_manager.terminated.cpu().numpy()
                fell_at = np.where(terminated & (fell_at == steps), t, fell_at)
                data = self.robot_entity.data
                root_pos[:, t] = data.root_link_pos_w.cpu().numpy()
                root_quat[:, t] = data.root_link_quat_w.cpu().numpy()
                quat = data.body_link_quat_w[:, body_index]
                points = data.body_link_pos_w[:, body_index] + quat_apply(quat, offsets.expand(env.num_envs, -1, -1))
                keys[:, t, present] = points.cpu().numpy()
                joint_pos[:, t] = data.joint_pos.cpu().numpy()
                joint_vel[:, t] = data.joint_vel.cpu().numpy()
        command.held_latent = None
        return HeldRollout(root_pos, root_quat, keys, fell_at, joint_pos, joint_vel)

    def close(self) -> None:
        self.env.close()


def joint_mae(joint_pos, reference_joint_pos):
    """``(N,)`` mean over joints of ``|q - q_ref|`` [rad]; inputs ``(N, n)`` tensors."""
    return (joint_pos - reference_joint_pos).abs().mean(-1)


def mpjpe_local(root_pos_w, root_quat_w, key_pos_w, ref_root_pos_w, ref_root_quat_w, ref_key_pos_w):
    """``(N,)`` mean over key bodies of the distance [m] between executed and reference key-body
    positions, each expressed in its own root frame. Roots ``(N, 3)`` / ``(N, 4)`` wxyz, keys ``(N, K, 3)``."""
    from mjlab.utils.lab_api.math import quat_apply_inverse

    keys = key_pos_w.shape[1]
    local = quat_apply_inverse(root_quat_w[:, None].expand(-1, keys, -1), key_pos_w - root_pos_w[:, None])
    ref_local = quat_apply_inverse(
        ref_root_quat_w[:, None].expand(-1, keys, -1), ref_key_pos_w - ref_root_pos_w[:, None]
    )
    return (local - ref_local).norm(dim=-1).mean(-1)


def check_robot(identity: dict, robot: RobotModel, policy_file: Path) -> None:
    """Refuse a checkpoint trained for another robot or robot config."""
    if identity["robot"] != robot.name or identity["robot_config_sha256"] != robot.config.sha256:
        raise InputError(
            f"{policy_file}: tracker trained for robot {identity['robot']!r} (config {identity['robot_config_sha256'][:12]}), "
            f"not for robot {robot.name!r} (config {robot.config.sha256[:12]})"
        )


def check_observations(identity: dict, robot: RobotModel, env, policy_file: Path) -> None:
    """Refuse a checkpoint trained on another observation layout (task config)."""
    shapes = {k: list(v.shape[1:]) for k, v in env.get_observations().items()}
    if shapes != identity["observation_shapes"]:
        raise InputError(
            f"{policy_file}: tracker for robot {robot.name!r} was trained on observations {identity['observation_shapes']}, "
            f"this task config gives {shapes}"
        )


def summarise(results: list[ClipResult], clips: list[str] | None = None) -> dict[str, float]:
    """Means over ``clips`` (all by default): joint MAE, mpjpe_local (step-weighted) and fall rate."""
    chosen = [r for r in results if clips is None or r.clip in clips]
    if not chosen:
        return {}
    steps = np.array([r.steps for r in chosen], dtype=float)
    weights = steps / max(steps.sum(), 1.0)
    return {
        "clips": len(chosen),
        "steps": int(steps.sum()),
        "joint_mae_rad": float(np.dot(weights, [r.joint_mae_rad for r in chosen])),
        "mpjpe_local_m": float(np.dot(weights, [r.mpjpe_local_m for r in chosen])),
        "fall_rate": float(np.mean([r.fell for r in chosen])),
    }

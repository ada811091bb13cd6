"""Goal reaching, closed loop: a sequence of goal poses, each prompted by the latent of that pose.

Goals are validation frames drawn with a seed (:func:`draw_goals`) among the frames that end a
full encoder window, so ``z_goal`` is the robot's causal encoder output on the window ending at
the goal pose. Each env starts from the robot's standing pose and is prompted with its goals one
after the other, ``goal_steps`` control steps each (:class:`GoalSchedule`): the first goal's
latent is held from the start; every later switch walks from the previous goal's latent to the
next one along the great circle of the radius-16 sphere (:func:`slerp_on_sphere`) over
``transition_steps`` steps, then holds it.

Metrics per goal (:func:`goal_errors`): the joint MAE [rad] between the robot's joints and the goal
pose over the last second of the goal's steps, i.e. just before the next switch (``NaN`` where the
robot fell before that second ended); per switch (:func:`peak_joint_accelerations`): the peak joint
acceleration [rad/s^2] during the transition (the largest ``|Δq̇| / Δt`` over joints and steps,
from the simulator's joint velocities at the control rate), the smoothness figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crossbfm.errors import ConfigError, InputError

LATENT_RADIUS = 16.0
"""The latent sphere's radius, sqrt(256)."""


@dataclass(frozen=True)
class GoalSchedule:
    """How long each goal is prompted, in control steps (50 Hz)."""

    goal_steps: int
    """Steps per goal, its transition included."""
    transition_steps: int
    """Steps of the on-sphere interpolation from the previous goal's latent (0: an abrupt switch)."""
    window_steps: int
    """Last steps of each goal that are scored (one second)."""

    def __post_init__(self) -> None:
        if (
            self.transition_steps < 0
            or self.window_steps < 1
            or self.goal_steps < self.transition_steps + self.window_steps
        ):
            raise ConfigError(
                f"goal schedule: need goal_steps >= transition_steps + window_steps with transition_steps >= 0 "
                f"and window_steps >= 1; got {self.goal_steps}, {self.transition_steps}, {self.window_steps}"
            )

    def total_steps(self, num_goals: int) -> int:
        return num_goals * self.goal_steps

    def scored_window(self, goal: int) -> slice:
        """Steps of goal ``goal`` whose joint error is scored: its last ``window_steps``."""
        end = (goal + 1) * self.goal_steps
        return slice(end - self.window_steps, end)

    def transition_window(self, goal: int) -> slice:
        """Steps of the switch into goal ``goal >= 1`` (its first ``transition_steps``, at least one step)."""
        if goal < 1:
            raise InputError("the first goal is held from the start: it has no transition")
        start = goal * self.goal_steps
        return slice(start, start + max(self.transition_steps, 1))


def draw_goals(clip_lengths: Sequence[int], first_frame: int, count: int, seed: int) -> list[tuple[int, int]]:
    """``count`` ``(clip index, frame)`` goal frames drawn uniformly, without replacement, among the
    frames ``>= first_frame`` of every clip (the frames that end a full encoder window)."""
    pool = [(c, f) for c, length in enumerate(clip_lengths) for f in range(first_frame, int(length))]
    if count < 1 or count > len(pool):
        raise InputError(
            f"goal reaching wants {count} goal frames; the validation clips have {len(pool)} frames "
            f"that end a full encoder window of {first_frame + 1}"
        )
    chosen = np.random.default_rng(seed).choice(len(pool), size=count, replace=False)
    return [pool[i] for i in chosen]


def slerp_on_sphere(
    start: np.ndarray, end: np.ndarray, fractions: np.ndarray, radius: float = LATENT_RADIUS
) -> np.ndarray:
    """``(len(fractions), d)`` points along the great circle from ``start`` to ``end`` (``(d,)``
    each, any non-zero norm) on the sphere of ``radius``; fraction 0 is ``start``'s direction, 1 ``end``'s."""
    from scipy.spatial import geometric_slerp

    start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    norms = np.linalg.norm(start), np.linalg.norm(end)
    if min(norms) == 0:
        raise InputError("cannot interpolate on the sphere from or to a zero latent")
    unit = geometric_slerp(start / norms[0], end / norms[1], np.asarray(fractions, dtype=np.float64))
    return radius * np.atleast_2d(unit)


def latent_schedule(goal_latents: np.ndarray, schedule: GoalSchedule, radius: float = LATENT_RADIUS) -> np.ndarray:
    """``(G * goal_steps, d)`` float32 latent per control step for the goals ``(G, d)`` in order."""
    goals = np.asarray(goal_latents, dtype=np.float64)
    if goals.ndim != 2 or len(goals) == 0:
        raise InputError(f"goal latents must be (G >= 1, d), got {goals.shape}")
    steps = [np.repeat(radius * goals[:1] / np.linalg.norm(goals[0]), schedule.goal_steps, axis=0)]
    held = schedule.goal_steps - schedule.transition_steps
    for previous, goal in zip(goals[:-1], goals[1:], strict=True):
        if schedule.transition_steps:  # step k of the switch is at fraction (k + 1) / transition_steps
            fractions = np.arange(1, schedule.transition_steps + 1) / schedule.transition_steps
            steps.append(slerp_on_sphere(previous, goal, fractions, radius))
        steps.append(np.repeat(radius * goal[None] / np.linalg.norm(goal), held, axis=0))
    return np.concatenate(steps).astype(np.float32)


def goal_errors(joint_pos: np.ndarray, goal_joint_pos: np.ndarray, schedule: GoalSchedule, fell_at: int) -> np.ndarray:
    """``(G,)`` joint MAE [rad] to each goal ``(G, n)`` over its scored window of ``joint_pos``
    ``(T, n)``; ``NaN`` for a goal whose window does not end before the fall at step ``fell_at``."""
    joint_pos, goals = np.asarray(joint_pos, dtype=np.float64), np.asarray(goal_joint_pos, dtype=np.float64)
    if joint_pos.ndim != 2 or goals.ndim != 2 or joint_pos.shape[1] != goals.shape[1]:
        raise InputError(f"goal errors need joints (T, n) and goals (G, n), got {joint_pos.shape} and {goals.shape}")
    if len(joint_pos) < schedule.total_steps(len(goals)):
        raise InputError(
            f"{len(goals)} goals of {schedule.goal_steps} steps need {schedule.total_steps(len(goals))} steps, got {len(joint_pos)}"
        )
    errors = np.full(len(goals), np.nan)
    for g, goal in enumerate(goals):
        window = schedule.scored_window(g)
        if window.stop <= fell_at:
            errors[g] = np.abs(joint_pos[window] - goal).mean()
    return errors


def peak_joint_accelerations(
    joint_vel: np.ndarray, schedule: GoalSchedule, num_goals: int, dt_s: float, fell_at: int
) -> np.ndarray:
    """``(G - 1,)`` peak ``|q̇_t - q̇_{t-1}| / dt_s`` [rad/s^2] over joints and the steps of each
    switch (:meth:`GoalSchedule.transition_window`) in ``joint_vel`` ``(T, n)`` [rad/s]; ``NaN``
    where the robot fell before the transition ended."""
    joint_vel = np.asarray(joint_vel, dtype=np.float64)
    peaks = np.full(max(num_goals - 1, 0), np.nan)
    for g in range(1, num_goals):
        window = schedule.transition_window(g)
        if window.stop <= fell_at:
            change = joint_vel[window] - joint_vel[window.start - 1 : window.stop - 1]
            peaks[g - 1] = np.abs(change).max() / dt_s
    return peaks


def standing_reference(robot, latent: np.ndarray, seconds: float = 1.0):
    """A :class:`~crossbfm.datasets.reference_motion.ReferenceMotion` of ``robot`` standing still in
    its standing pose at 50 Hz (the start state of goal reaching); ``latent`` ``(d,)`` fills its field."""
    from crossbfm.datasets.reference_motion import resample_motion
    from crossbfm.datasets.robot_motion import RobotMotion
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    frames = max(int(round(seconds * CONTROL_RATE_HZ)), 2)
    motion = RobotMotion(
        clip="standing",
        robot=robot.name,
        fps=CONTROL_RATE_HZ,
        joint_names=tuple(robot.joint_names),
        key_present=robot.key_present,
        qpos=np.tile(robot.standing_qpos, (frames, 1)),
        qvel=np.zeros((frames, robot.model.nv)),
        key_body_pos_w=np.full((frames, 8, 3), np.nan),
    )
    latents = np.tile(np.asarray(latent, dtype=np.float32), (frames, 1))
    return resample_motion(robot, motion, latents, rate_hz=CONTROL_RATE_HZ, where=f"robot {robot.name!r} standing pose")

"""Goal reaching's hand-computable pieces: the on-sphere schedule, the scored windows, the smoothness metric."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.errors import ConfigError, InputError
from crossbfm.evaluate.goal import (
    GoalSchedule,
    draw_goals,
    goal_errors,
    latent_schedule,
    peak_joint_accelerations,
    slerp_on_sphere,
)


def _directions(count: int, dim: int = 256, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(count, dim)) * 3.0  # any norm: the schedule projects


def test_sphere_interpolation_stays_on_the_sphere_and_walks_the_great_circle():
    start, end = _directions(2)
    fractions = np.linspace(0.0, 1.0, 11)
    path = slerp_on_sphere(start, end, fractions)
    np.testing.assert_allclose(np.linalg.norm(path, axis=1), 16.0, rtol=1e-12)
    np.testing.assert_allclose(path[0], 16 * start / np.linalg.norm(start), atol=1e-12)
    np.testing.assert_allclose(path[-1], 16 * end / np.linalg.norm(end), atol=1e-12)
    # equal angular steps along the arc: the angle from the start grows linearly with the fraction
    total = np.arccos(start @ end / np.linalg.norm(start) / np.linalg.norm(end))
    angles = np.arccos(np.clip(path @ start / (16 * np.linalg.norm(start)), -1, 1))
    np.testing.assert_allclose(angles, fractions * total, atol=1e-7)  # arccos near 1: ~1e-8
    with pytest.raises(InputError, match="zero latent"):
        slerp_on_sphere(np.zeros(256), end, fractions)


def test_latent_schedule_holds_each_goal_and_slerps_between_them():
    goals = _directions(3, seed=1)
    schedule = GoalSchedule(goal_steps=60, transition_steps=10, window_steps=50)
    plan = latent_schedule(goals, schedule)
    assert plan.shape == (180, 256) and plan.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(plan, axis=1), 16.0, rtol=1e-6)
    unit = 16 * goals / np.linalg.norm(goals, axis=1, keepdims=True)
    np.testing.assert_allclose(plan[:60], np.repeat(unit[:1], 60, axis=0), atol=1e-5)  # first goal from the start
    np.testing.assert_allclose(plan[70:120], np.repeat(unit[1:2], 50, axis=0), atol=1e-5)
    np.testing.assert_allclose(plan[69], unit[1], atol=1e-5)  # the transition's last step reaches the goal
    # inside the switch the latent moves away from goal 0 and towards goal 1 step by step
    to_previous = plan[59:70] @ unit[0]
    to_next = plan[59:70] @ unit[1]
    assert np.all(np.diff(to_previous) < 0) and np.all(np.diff(to_next) > 0)
    abrupt = latent_schedule(goals, GoalSchedule(goal_steps=60, transition_steps=0, window_steps=50))
    np.testing.assert_allclose(abrupt[60], unit[1], atol=1e-5)


def test_schedule_scores_the_last_second_before_each_switch():
    schedule = GoalSchedule(goal_steps=150, transition_steps=25, window_steps=50)
    assert [schedule.scored_window(g) for g in range(3)] == [slice(100, 150), slice(250, 300), slice(400, 450)]
    assert schedule.transition_window(2) == slice(300, 325)
    with pytest.raises(ConfigError, match="goal_steps >= transition_steps \\+ window_steps"):
        GoalSchedule(goal_steps=60, transition_steps=20, window_steps=50)


def test_goal_errors_average_the_window_and_drop_goals_after_a_fall():
    schedule = GoalSchedule(goal_steps=6, transition_steps=1, window_steps=2)
    goals = np.array([[0.0, 0.0], [1.0, -1.0], [2.0, 2.0]])
    joints = np.zeros((18, 2))
    joints[4:6] = [[0.5, 0.0], [0.1, 0.2]]  # goal 0's window: steps 4, 5
    joints[10:12] = [[1.0, -1.0], [1.5, -1.0]]  # goal 1's window: steps 10, 11
    joints[:4] = 9.0  # outside every window: not scored
    errors = goal_errors(joints, goals, schedule, fell_at=18)
    np.testing.assert_allclose(errors, [(0.5 + 0.0 + 0.1 + 0.2) / 4, (0 + 0 + 0.5 + 0) / 4, 2.0])
    fallen = goal_errors(joints, goals, schedule, fell_at=11)  # fell inside goal 1's window
    assert fallen[0] == pytest.approx(errors[0]) and np.isnan(fallen[1:]).all()


def test_peak_joint_acceleration_of_a_synthetic_trajectory():
    dt = 0.02
    schedule = GoalSchedule(goal_steps=100, transition_steps=20, window_steps=50)
    steps = np.arange(300)
    velocity = np.zeros((300, 3))
    velocity[:, 0] = 0.3 * np.sin(steps * dt)  # smooth: |dv/dt| <= 0.3
    velocity[100:120, 1] = 4.0 * dt * np.arange(20)  # switch into goal 1: constant 4 rad/s^2
    velocity[120:, 1] = velocity[119, 1]
    velocity[205, 2] = 1.0  # a 50 rad/s^2 kick inside the switch into goal 2 (steps 200-219)
    peaks = peak_joint_accelerations(velocity, schedule, num_goals=3, dt_s=dt, fell_at=300)
    assert peaks[0] == pytest.approx(4.0, rel=1e-9)
    assert peaks[1] == pytest.approx(1.0 / dt, rel=1e-9)
    # a kick outside every transition is not counted; a fall before the second switch ends drops it
    velocity[205, 2], velocity[250, 2] = 0.0, 1.0
    peaks = peak_joint_accelerations(velocity, schedule, num_goals=3, dt_s=dt, fell_at=210)
    assert peaks[0] == pytest.approx(4.0, rel=1e-9) and np.isnan(peaks[1])


def test_goals_are_seeded_distinct_frames_that_end_a_full_window():
    drawn = draw_goals([70, 64, 100], first_frame=63, count=20, seed=4)
    assert drawn == draw_goals([70, 64, 100], first_frame=63, count=20, seed=4)
    assert drawn != draw_goals([70, 64, 100], first_frame=63, count=20, seed=5)
    assert len(set(drawn)) == 20 and all(f >= 63 and f < (70, 64, 100)[c] for c, f in drawn)
    with pytest.raises(InputError, match="45 frames"):
        draw_goals([70, 64, 100], first_frame=63, count=46, seed=0)

"""The evaluate report's tables from hand-made unit metrics: tracking, generalisation, goal, budgets."""

from __future__ import annotations

import csv

import pytest

from crossbfm.evaluate.report import generalisation_rows, goal_rows, tracking_rows, write_report

BUDGET = {"num_envs": 8, "iterations": 2, "env_steps": 384, "device": "cpu"}


def _figures(mae: float) -> dict:
    return {"clips": 2, "steps": 100, "joint_mae_rad": mae, "mpjpe_local_m": mae / 10, "fall_rate": 0.5}


def _rows() -> dict:
    latent = {
        feed: {"train": _figures(train), "validation": _figures(validation)}
        for feed, train, validation in (
            ("oracle", 0.10, 0.15),
            ("encoder", 0.20, 0.30),
            ("random_held", 0.50, 0.55),
            ("random_shuffled", 0.40, 0.45),
        )
    }
    goal_feed = {
        "joint_mae_rad": 0.2,
        "scored_goals": 3,
        "fall_rate": 0.25,
        "peak_joint_acc_rad_s2": 80.0,
        "mean_peak_joint_acc_rad_s2": 40.0,
    }
    return {
        "g1__latent__seed0__tracking": {
            "tracker": "g1__latent__seed0",
            "conditioning": "latent",
            "feeds": latent,
            "budget": BUDGET,
        },
        "g1__joint__seed0__tracking": {
            "tracker": "g1__joint__seed0",
            "conditioning": "joint",
            "feeds": {"reference": {"train": _figures(0.05), "validation": _figures(0.12)}},
            "budget": BUDGET,
        },
        "g1__latent__seed0__goal": {
            "tracker": "g1__latent__seed0",
            "goal": {
                "num_goals": 4,
                "sequences": 2,
                "goal_steps": 150,
                "transition_steps": 25,
                "window_steps": 50,
                "standing_joint_mae_rad": 0.35,
                "feeds": {"encoder": goal_feed, "random": {**goal_feed, "joint_mae_rad": 0.4}},
            },
            "budget": BUDGET,
        },
    }


def test_tracking_and_generalisation_rows_are_the_hand_computed_differences():
    (validation,) = tracking_rows(_rows(), "validation")
    assert validation["delta_cond_encoder_rad"] == pytest.approx(0.30 - 0.12)
    assert validation["gap_closed"] == pytest.approx((0.55 - 0.30) / (0.55 - 0.15))
    (row,) = generalisation_rows(_rows())
    assert row["oracle_train_rad"] == 0.10 and row["oracle_validation_rad"] == 0.15
    assert row["oracle_gap_rad"] == pytest.approx(0.05) and row["encoder_gap_rad"] == pytest.approx(0.10)


def test_report_writes_the_goal_table_with_its_schedule_and_budget(tmp_path):
    (goal,) = goal_rows(_rows())
    assert goal["encoder_joint_mae_rad"] == 0.2 and goal["random_joint_mae_rad"] == 0.4
    summary = write_report(_rows(), tmp_path)
    report = (tmp_path / "report.md").read_text()
    section = report[report.index("## Goal reaching") :]
    assert "4 goals in 2 sequences, 150 steps each, 25-step transitions, MAE over the last 50 steps" in section
    assert "8 envs x 2 iterations = 384 env steps, cpu (smoke budget" in section
    assert "| g1 | 0.2000 | 0.4000 | 0.3500 | 0.2500 | 0.2500 | 3 | 80.0000 | 40.0000 | 80.0000 |" in section
    assert "## Generalisation" in report and "not built" not in report
    with open(tmp_path / "report.csv", newline="") as f:
        tables = [r["table"] for r in csv.DictReader(f)]
    assert tables.count("goal") == 1 and tables.count("generalisation") == 1
    assert summary["goal_joint_mae_rad"] == {"g1": 0.2}

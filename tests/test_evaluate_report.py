"""The evaluate report's tables from hand-made unit metrics: tracking, generalisation, goal, encoder
variants in closed loop, budgets."""

from __future__ import annotations

import csv

import pytest

from crossbfm.evaluate.report import (
    NOT_CAUSAL,
    generalisation_rows,
    goal_rows,
    tracking_rows,
    variant_rows,
    write_report,
)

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


def _variant_unit(name: str, train_robots: list[str], fraction: float | None, validation_mae: float) -> dict:
    return {
        "tracker": "g1__latent__seed0",
        "conditioning": "latent",
        "feeds": {"encoder": {"train": _figures(0.2), "validation": _figures(validation_mae)}},
        "budget": BUDGET,
        "encoder_variant": {
            "name": name,
            "train_robots": train_robots,
            "hidden": 256,
            "data_fraction": fraction,
            "optimizer_steps": 40,
            "epochs": 20,
        },
    }


def test_variant_rows_set_each_variant_against_the_same_trackers_baselines(tmp_path):
    rows = {
        **_rows(),
        "g1__latent__seed0__variant__fraction__0.25": _variant_unit("fraction__0.25", ["g1", "h1"], 0.25, 0.33),
        "g1__latent__seed0__variant__loro__g1": _variant_unit("loro__g1", ["h1"], None, 0.40),
    }
    # the variant units leave the tracking table as it was
    assert tracking_rows(rows, "validation") == tracking_rows(_rows(), "validation")
    table = {r["variant"]: r for r in variant_rows(rows, "validation", ["bidirectional"])}
    assert list(table) == ["bidirectional", "fraction__0.25", "loro__g1"]
    quarter, held_out = table["fraction__0.25"], table["loro__g1"]
    unified_closed = (0.55 - 0.30) / (0.55 - 0.15)
    assert quarter["gap_closed"] == pytest.approx((0.55 - 0.33) / (0.55 - 0.15))
    assert quarter["tracking_cost"] == pytest.approx(0.33 / 0.30 - 1)  # 10 % worse than the unified ẑ
    assert quarter["gap_retained"] == pytest.approx((0.55 - 0.33) / (0.55 - 0.30))
    assert quarter["unified_gap_closed"] == pytest.approx(unified_closed) and quarter["data"] == "0.25"
    assert held_out["gap_closed"] == pytest.approx((0.55 - 0.40) / 0.40) and held_out["trained_on"] == "h1"
    assert held_out["data"] == "all" and held_out["fall_rate"] == 0.5 and held_out["mpjpe_local_m"] == 0.04
    assert table["bidirectional"] == {"robot": "g1", "seed": "seed0", "variant": "bidirectional", "status": NOT_CAUSAL}
    assert variant_rows(rows, "train")[0]["joint_mae_rad"] == 0.2
    summary = write_report(rows, tmp_path, not_causal_variants=["bidirectional"])
    report = (tmp_path / "report.md").read_text()
    section = report[report.index("## Encoder variants, closed-loop tracking (validation clips)") :]
    assert "8 envs x 2 iterations = 384 env steps, cpu (smoke budget" in section
    assert "| g1 | bidirectional |" + "  |" * 11 + " not applicable (not causal) |" in section
    assert "| g1 | fraction__0.25 | g1,h1 | 0.25 | H 256, 40 optimizer steps (20 epochs) | 0.3300 |" in section
    with open(tmp_path / "report.csv", newline="") as f:
        tables = [r["table"] for r in csv.DictReader(f)]
    assert tables.count("variants_validation") == 3 and tables.count("variants_train") == 3
    assert summary["variant_gap_closed"]["g1__loro__g1"] == pytest.approx(0.375)

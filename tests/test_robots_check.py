"""``pipeline robots check``: shipped robots pass against G1; a broken config is caught with its fix."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from crossbfm.robots.check import check_robot
from crossbfm.robots.config import CONFIG_DIR
from crossbfm.robots.resolve import ROBOT_PATH_ENV

SHIPPED = tuple(sorted(path.stem for path in CONFIG_DIR.glob("*.toml")))
FAST = ("g1", "t1")


def _broken_g1(tmp_path: Path) -> Path:
    """G1 with the left elbow offset by pi/2 and the right shoulder roll's sign flipped."""
    text = (CONFIG_DIR / "g1.toml").read_text().replace('name = "g1"', 'name = "g1_broken"')
    text = text.replace('left_elbow_joint = ["left_elbow", 1]', 'left_elbow_joint = ["left_elbow", 1, 1.5708]')
    text = text.replace('right_shoulder_roll_joint = ["right_shoulder_roll", 1]', 'right_shoulder_roll_joint = ["right_shoulder_roll", -1]')
    path = tmp_path / "g1_broken.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in SHIPPED])
def test_shipped_robot_follows_g1_conventions(name, shared, monkeypatch):
    monkeypatch.setenv(ROBOT_PATH_ENV, str(shared / "menagerie"))
    result = check_robot(name)
    assert result.failures == (), [(s.slot, s.error_rad, s.note) for s in result.failures]
    checked = [s for s in result.slots if s.status == "ok"]
    # limbs are really compared, not skipped (the Berkeley Humanoid has 12 leg joints, its canted hips approximate)
    assert len(checked) >= min(8, len(result.slots) // 2), result.slots
    assert all(s.error_rad <= 0.6 for s in checked)
    assert {s.status for s in result.slots} <= {"ok", "approximate", "not checked"}


def test_broken_elbow_offset_and_flipped_sign_are_caught_with_their_fixes(tmp_path):
    result = check_robot(str(_broken_g1(tmp_path)))
    failures = {s.slot: s for s in result.failures}
    assert set(failures) == {"left_elbow", "right_shoulder_roll"}
    assert failures["left_elbow"].fix == 'left_elbow_joint = ["left_elbow", 1]'
    assert failures["left_elbow"].error_rad == pytest.approx(math.pi / 2, abs=0.05)
    assert "neutral" in failures["left_elbow"].note  # the constant offset shows in the neutral pose
    assert failures["right_shoulder_roll"].fix == 'right_shoulder_roll_joint = ["right_shoulder_roll", 1]'
    assert failures["right_shoulder_roll"].error_rad == pytest.approx(1.2, abs=0.05)  # turned the other way: 2 x 0.6 rad
    others = [s for s in result.slots if s.slot not in failures]
    assert all(s.status != "fail" for s in others)  # the shoulder/wrist slots of the broken arm are not blamed
    assert any("waist_yaw_link" in w for w in result.warnings)  # bodies without collision geoms are named


@pytest.mark.slow
def test_check_command_prints_the_fix_and_exits_2(tmp_path):
    command = [sys.executable, "-c", "from crossbfm.pipeline.cli import main; main()", "robots", "check"]
    broken = subprocess.run([*command, str(_broken_g1(tmp_path))], capture_output=True, text=True, env=_env())
    assert broken.returncode == 2, broken.stderr
    assert 'left_elbow_joint = ["left_elbow", 1]' in broken.stdout and "without collision geoms" in broken.stdout
    missing = subprocess.run([*command, str(tmp_path / "nope.toml")], capture_output=True, text=True, env=_env())
    assert missing.returncode == 2 and "nope.toml does not exist" in missing.stderr


def _env() -> dict[str, str]:
    import os

    return {**os.environ, "COLUMNS": "250"}

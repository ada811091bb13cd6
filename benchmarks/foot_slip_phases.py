"""Where contact-point foot slip (b) comes from: each (foot, frame) step counted by the metric, by
the human foot's phase, for CrossBFM's mink run beside the human toe's own figure.

    python benchmarks/foot_slip_phases.py [--robots g1 t1 n1] [--clips ...] [--frames 300] [--json FILE]

Phases of a step ``t -> t + 1`` of one foot: ``stance`` (the human foot in contact on both
frames), ``touchdown/lift-off`` (in contact on one), and between contacts ``swing, toe low`` (the
human toe within the metric's 2 cm band on both frames), ``swing, heel low`` (the heel, not the
toe) and ``swing, clear`` (neither). For each phase: the steps the metric counts, their mean
speed, and their share of the mean slip [cm/s] (the phases' shares add up to the figure).
``--no-swing-lift`` runs with ``swing_clearance_m = 0`` (the robot foot may skim the floor between
human contacts). Needs ../shared (set ``CROSSBFM_SHARED`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import mujoco
import numpy as np

from crossbfm.datasets.bvh import load_bvh
from crossbfm.paths import shared_dir
from crossbfm.retarget.ground import GroundSettings, analyse_human_ground
from crossbfm.retarget.retargeter import retarget_clip
from crossbfm.retarget.slip import NEAR_FLOOR_M, lowest_material_points_w
from crossbfm.retarget.targets import TargetSettings, human_heel_points_w
from crossbfm.robots import compile_robot

CLIPS = ("dance1_subject1", "walk4_subject1", "fallAndGetUp1_subject1", "obstacles1_subject1")
PHASES = ("stance", "touchdown/lift-off", "swing, toe low", "swing, heel low", "swing, clear")


def _both(mask: np.ndarray) -> np.ndarray:
    return mask[:-1] & mask[1:]


def _phases(contact: np.ndarray, toe_low: np.ndarray, heel_low: np.ndarray) -> np.ndarray:
    """``(T - 1,)`` phase index of each step of one foot."""
    swing = ~contact[:-1] & ~contact[1:]
    phase = np.full(len(contact) - 1, PHASES.index("swing, clear"))
    phase[swing & _both(heel_low)] = PHASES.index("swing, heel low")
    phase[swing & _both(toe_low)] = PHASES.index("swing, toe low")
    phase[contact[:-1] != contact[1:]] = PHASES.index("touchdown/lift-off")
    phase[_both(contact)] = PHASES.index("stance")
    return phase


def clip_steps(robot, human, targets: TargetSettings) -> dict[str, list[np.ndarray]]:
    """Per foot: phase, robot step speed [m/s] and counted mask, human toe speed and counted mask."""
    result = retarget_clip(human, robot, targets=targets)
    model, data = robot.model, mujoco.MjData(robot.model)
    geom_xpos = np.empty((human.num_frames, model.ngeom, 3))
    geom_xmat = np.empty((human.num_frames, model.ngeom, 9))
    for t, q in enumerate(result.motion.qpos):  # after the ground shift: the floor is z = 0
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        geom_xpos[t], geom_xmat[t] = data.geom_xpos, data.geom_xmat
    ground = analyse_human_ground(human, GroundSettings())
    leg = result.metrics["scale_leg"]
    toes = leg * human.joint_pos_w[:, [human.skeleton.index("LeftToe"), human.skeleton.index("RightToe")]]
    heels = leg * human_heel_points_w(human, ground)
    floor_z = leg * ground.floor_z_m
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("phase", "robot", "robot_kept", "toe", "toe_kept")}
    for side, body in enumerate(robot.key_body_ids[[1, 5]]):
        now, later = lowest_material_points_w(robot.collision, geom_xpos, geom_xmat, int(body))
        toe_low = toes[:, side, 2] - floor_z <= NEAR_FLOOR_M
        out["phase"].append(_phases(ground.foot_contact[:, side], toe_low, heels[:, side, 2] - floor_z <= NEAR_FLOOR_M))
        out["robot"].append(np.linalg.norm(later[:, :2] - now[:-1, :2], axis=-1) / human.dt_s)
        out["robot_kept"].append((now[:-1, 2] <= NEAR_FLOOR_M) & (later[:, 2] <= NEAR_FLOOR_M))
        out["toe"].append(np.linalg.norm(np.diff(toes[:, side, :2], axis=0), axis=-1) / human.dt_s)
        out["toe_kept"].append(_both(toe_low))
    return out


def breakdown(phase: np.ndarray, speed: np.ndarray, kept: np.ndarray) -> dict[str, dict[str, float]]:
    """Per phase: counted steps, their mean speed and share of the overall mean [m/s]."""
    total = max(int(kept.sum()), 1)
    rows = {}
    for k, name in enumerate(PHASES):
        chosen = kept & (phase == k)
        rows[name] = {
            "steps": int(chosen.sum()),
            "mean_m_s": float(speed[chosen].mean()) if chosen.any() else 0.0,
            "share_m_s": float(speed[chosen].sum() / total),
        }
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["g1", "t1", "n1"])
    parser.add_argument("--clips", nargs="+", default=list(CLIPS))
    parser.add_argument("--frames", type=int, default=300, help="first N frames of each clip (0: whole clips)")
    parser.add_argument("--no-swing-lift", action="store_true")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    shared = shared_dir()
    os.environ.setdefault("CROSSBFM_ROBOT_PATH", str(shared / "menagerie"))
    targets = TargetSettings(swing_clearance_m=0.0) if args.no_swing_lift else TargetSettings()
    humans = []
    for clip in args.clips:
        human = load_bvh(shared / "data" / "lafan1" / f"{clip}.bvh")
        humans.append(human.slice_frames(0, args.frames) if args.frames else human)
    report = {}
    for name in args.robots:
        robot = compile_robot(name)
        steps: dict[str, list[np.ndarray]] = {}
        for human in humans:
            for key, arrays in clip_steps(robot, human, targets).items():
                steps.setdefault(key, []).extend(arrays)
        joined = {key: np.concatenate(arrays) for key, arrays in steps.items()}
        report[name] = {
            "robot": breakdown(joined["phase"], joined["robot"], joined["robot_kept"]),
            "human_toe": breakdown(joined["phase"], joined["toe"], joined["toe_kept"]),
        }
        print(f"\n{name}: contact-point slip (b) by the human foot's phase, all steps of {len(humans)} clips pooled")
        print(f"{'phase':20s} {'robot steps':>11s} {'mean cm/s':>10s} {'share cm/s':>10s}"
              f" {'toe steps':>10s} {'mean cm/s':>10s} {'share cm/s':>10s}")
        for phase in PHASES:
            r, h = report[name]["robot"][phase], report[name]["human_toe"][phase]
            print(f"{phase:20s} {r['steps']:11d} {100 * r['mean_m_s']:10.1f} {100 * r['share_m_s']:10.2f}"
                  f" {h['steps']:10d} {100 * h['mean_m_s']:10.1f} {100 * h['share_m_s']:10.2f}")
        r_sum = sum(v["share_m_s"] for v in report[name]["robot"].values())
        h_sum = sum(v["share_m_s"] for v in report[name]["human_toe"].values())
        print(f"{'all':20s} {'':11s} {'':10s} {100 * r_sum:10.2f} {'':10s} {'':10s} {100 * h_sum:10.2f}")
    if args.json:
        args.json.write_text(json.dumps({"clips": args.clips, "frames": args.frames, "swing_lift": not args.no_swing_lift,
                                         "robots": report}, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

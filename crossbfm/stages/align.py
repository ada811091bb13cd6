"""Align stage: every robot's clip on the human clip's timeline, as 163-d canonical frames.

Work split:

* shared unit ``robot_stats``: per robot, SCALE = the median root height over its whole corpus
  (every retargeted clip) and quantiles of the height features reward prompting thresholds on
  (:mod:`crossbfm.align.distributions`). Written as ``robot_stats.json``. It reads the whole
  retarget entry, so any retargeted clip changing re-derives SCALE and re-aligns everything.
* one unit per clip x robot (``unit_name(clip, robot)``): checks that the robot clip has exactly
  the human clip's frame timestamps (refusing a mismatch with both counts and the first differing
  frame), then writes ``canonical.mcap`` (layout in :mod:`crossbfm.datasets.canonical`).

Stage outputs: ``robot_stats.json`` (``{robot: {scale_m, frames, quantiles}}``), with the scales
also in the manifest metrics (``pipeline show align``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from crossbfm.errors import InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, StageEntry, UnitRecord, UnitSpec

ROBOT_STATS_FILE = "robot_stats.json"
CANONICAL_FILE = "canonical.mcap"


@dataclass(frozen=True, kw_only=True)
class AlignParams(Params):
    robots: tuple[str, ...] = ()
    """Robots to align; empty means every robot the retarget stage produced."""


class AlignStage(Stage):
    name = "align"
    Params = AlignParams
    inputs = ("ingest", "retarget")
    libraries = ("numpy", "mujoco")
    description = "canonical 163-d frames per robot on the human timeline"
    unit_scoped_params = ("robots",)

    def validate(self, ctx: StageContext) -> None:
        produced = {robot for _, _, robot in retargeted_pairs(ctx.input("retarget"))}
        missing = set(ctx.params.robots) - produced
        if missing:
            raise InputError(
                f"align.robots names {sorted(missing)}, which the retarget stage did not produce "
                f"(it has {sorted(produced)})"
            )

    def shared_unit(self, ctx: StageContext) -> UnitSpec:
        return UnitSpec("robot_stats", reads={"retarget": None})

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        return [
            UnitSpec(name, reads={"retarget": (name,), "ingest": (clip,)}, labels={"clip": clip, "robot": robot})
            for name, clip, robot in retargeted_pairs(ctx.input("retarget"), ctx.params.robots)
        ]

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping:
        if unit.name == "robot_stats":
            return _robot_stats(ctx, out_dir)
        return _align_unit(ctx, unit, out_dir)

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping:
        shutil.copyfile(ctx.shared_dir / ROBOT_STATS_FILE, out_dir / ROBOT_STATS_FILE)
        stats = json.loads((out_dir / ROBOT_STATS_FILE).read_text())
        return {
            "scale_m": {robot: s["scale_m"] for robot, s in stats.items()},
            "frames": {robot: s["frames"] for robot, s in stats.items()},
            "units": len(units),
        }


def retargeted_pairs(retarget: StageEntry, robots: Sequence[str] = ()) -> list[tuple[str, str, str]]:
    """``(retarget unit, clip, robot)`` for each retargeted clip x robot (only ``robots`` if given)."""
    pairs = []
    for name in retarget.unit_names:
        clip, robot = name.rsplit("__", 1)
        if not robots or robot in robots:
            pairs.append((name, clip, robot))
    return pairs


def _robot_stats(ctx: StageContext, out_dir: Path) -> Mapping:
    import numpy as np

    from crossbfm.align.distributions import height_features, quantiles
    from crossbfm.datasets.robot_motion import read_robot_motion

    retarget = ctx.input("retarget")
    root_heights: dict[str, list[np.ndarray]] = {}
    heights: dict[str, dict[str, list[np.ndarray]]] = {}
    for name, _, robot in retargeted_pairs(retarget, ctx.params.robots):
        motion = read_robot_motion(retarget.unit_dir(name) / "motion.mcap")
        present = motion.key_present
        root_heights.setdefault(robot, []).append(motion.root_pos_w[:, 2])
        for feature, values in height_features(motion.root_pos_w, motion.key_body_pos_w, present).items():
            heights.setdefault(robot, {}).setdefault(feature, []).append(values)
    stats = {}
    for robot in sorted(root_heights):
        all_heights = np.concatenate(root_heights[robot])
        stats[robot] = {
            "scale_m": round(float(np.median(all_heights)), 6),
            "frames": int(all_heights.size),
            "quantiles": {f: quantiles(np.concatenate(v)) for f, v in sorted(heights[robot].items())},
        }
    (out_dir / ROBOT_STATS_FILE).write_text(json.dumps(stats, indent=1, sort_keys=True) + "\n")
    return {"scale_m": {robot: s["scale_m"] for robot, s in stats.items()}}


def _log_times(path: Path, topic: str):
    """(T,) int64 log times [ns] of a channel's messages."""
    from crossbfm.datasets.mcap_io import McapReader

    with McapReader(path) as mcap_in:
        return mcap_in.read_arrays(topic, fields=())["log_time_ns"]


def _align_unit(ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping:
    import numpy as np

    from crossbfm.align.features import canonical_frames, slot_angles
    from crossbfm.datasets.canonical import write_canonical
    from crossbfm.datasets.human_mcap import MOTION_TOPIC as HUMAN_TOPIC
    from crossbfm.datasets.robot_motion import MOTION_TOPIC as ROBOT_TOPIC
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.stages.ingest import MOTION_FILE as HUMAN_FILE
    from crossbfm.stages.retarget import recorded_robot

    clip, robot = unit.labels["clip"], unit.labels["robot"]
    motion_path = ctx.input("retarget").unit_dir(unit.name) / "motion.mcap"
    human_times = _log_times(ctx.input("ingest").unit_dir(clip) / HUMAN_FILE, HUMAN_TOPIC)
    _check_timeline(human_times, _log_times(motion_path, ROBOT_TOPIC), clip, robot, motion_path)
    motion = read_robot_motion(motion_path)

    config = recorded_robot(ctx.input("retarget"), robot)
    scale_m = json.loads((ctx.shared_dir / ROBOT_STATS_FILE).read_text())[robot]["scale_m"]
    slots, slot_present = slot_angles(motion.joint_pos_rad, motion.joint_names, config.joint_slots)
    key_present = motion.key_present.astype(np.float64)
    frames = canonical_frames(
        root_pos_w=motion.root_pos_w,
        root_quat_w=motion.root_quat_w,
        key_body_pos_w=motion.key_body_pos_w,
        key_body_present=key_present,
        slot_pos=slots,
        slot_present=slot_present,
        fps=motion.fps,
        scale_m=scale_m,
    )
    if not np.isfinite(frames).all():
        bad = int(np.argwhere(~np.isfinite(frames))[0, 0])
        raise InputError(f"{motion_path}: clip {clip!r} robot {robot!r}: non-finite canonical frame at frame {bad}")
    write_canonical(
        out_dir / CANONICAL_FILE,
        frames,
        human_times,
        {"clip": clip, "robot": robot, "fps": repr(motion.fps), "scale_m": repr(scale_m), "layout": "crossbfm.canonical.v1"},
    )
    return {
        "frames": int(frames.shape[0]),
        "scale_m": scale_m,
        "slots_present": int(slot_present.sum()),
        "key_bodies_present": int(key_present.sum()),
    }


def _check_timeline(human_ns, robot_ns, clip: str, robot: str, path: Path) -> None:
    import numpy as np

    if len(human_ns) != len(robot_ns):
        raise InputError(
            f"{path}: clip {clip!r} robot {robot!r} has {len(robot_ns)} frames but the human clip has {len(human_ns)}; "
            "every robot must share the human clip's timeline"
        )
    differ = np.flatnonzero(np.asarray(human_ns) != np.asarray(robot_ns))
    if differ.size:
        i = int(differ[0])
        raise InputError(
            f"{path}: clip {clip!r} robot {robot!r}: frame {i} is at {robot_ns[i]} ns but the human frame is at "
            f"{human_ns[i]} ns ({differ.size} frames differ); every robot must share the human clip's timeline"
        )

"""Retarget stage: every ingested clip onto every robot (mink or placo IK), on the clip's timeline.

Units: one per clip x robot (``unit_name(clip, robot)``), each reading its clip's ``human.mcap``
and writing ``motion.mcap`` (:mod:`crossbfm.datasets.robot_motion`); its metrics are the quality
figures of :mod:`crossbfm.retarget.metrics`. A unit's fingerprint holds the robot config's
sha256 and the hash of the model files, so editing a robot re-runs only that robot's units.
``finalize`` writes ``summary.json``: per robot, the metrics averaged over clips (worst case for
maxima and lowest points), also returned as the stage metrics; and ``robot_configs.json``: per
robot, the config file it was built from (absolute path) and that file's sha256. Every later stage
and command (align, tracker, evaluate, view, release) takes its robots from that record
(:func:`recorded_robot`), so a robot given to retarget by ``.toml`` path works everywhere.

Robots whose model does not resolve (the Fourier N1 needs ``$CROSSBFM_ROBOT_PATH``) are left
out with the reason in the stage metrics when ``missing_robots = "skip"`` (the default), or
fail validation when ``"fail"``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import (
    JSONValue,
    Params,
    Stage,
    StageContext,
    StageEntry,
    UnitRecord,
    UnitSpec,
    unit_name,
)
from crossbfm.stages.ingest import MOTION_FILE as HUMAN_FILE

MOTION_FILE = "motion.mcap"
SUMMARY_FILE = "summary.json"
CATALOG_FILE = "catalog.json"
ROBOT_CONFIGS_FILE = "robot_configs.json"
_MAX_KEYS = ("key_body_error_max_m", "joint_limit_violations", "joint_limit_max_overshoot_rad", "ik_iterations_max")


@dataclass(frozen=True, kw_only=True)
class RetargetParams(Params):
    robots: tuple[str, ...] = ("g1", "t1", "h1", "n1")
    """Registry names or robot-config ``.toml`` paths."""
    missing_robots: Literal["skip", "fail"] = "skip"
    backend: Literal["mink", "placo"] = "mink"
    max_iterations: int = 2
    first_frame_iterations: int = 60
    orientation_first_iterations: int = 20
    tolerance_rad: float = 1e-3
    posture_weight: float = 0.02
    damping: float = 1e-3
    velocity_limits: bool = True
    self_collision: bool = False
    """mink's collision-avoidance limit between limbs and trunk (mink backend only; slower)."""
    self_collision_distance_m: float = 0.01
    bone_scales: Literal["per_bone", "per_limb"] = "per_bone"
    foot_clearance: bool = True
    stance_foot_lock: bool = True
    lock_release_s: float = 0.2
    swing_clearance_m: float = 0.03
    """A foot the human has not planted keeps its sole at least this high [m] (0: off)."""
    swing_ramp_s: float = 0.13
    contact_height_m: float = 0.03
    contact_speed_m_s: float = 0.3
    ground_deadband_m: float = 0.05


def _settings(params: RetargetParams):
    from crossbfm.retarget.base import IKSettings
    from crossbfm.retarget.ground import GroundSettings
    from crossbfm.retarget.targets import TargetSettings

    ik = IKSettings(
        max_iterations=params.max_iterations,
        first_frame_iterations=params.first_frame_iterations,
        orientation_first_iterations=params.orientation_first_iterations,
        tolerance_rad=params.tolerance_rad,
        posture_weight=params.posture_weight,
        damping=params.damping,
        velocity_limits=params.velocity_limits,
        self_collision=params.self_collision,
        self_collision_distance_m=params.self_collision_distance_m,
    )
    ground = GroundSettings(
        contact_height_m=params.contact_height_m,
        contact_speed_m_s=params.contact_speed_m_s,
        deadband_m=params.ground_deadband_m,
    )
    targets = TargetSettings(
        bone_scales=params.bone_scales,
        foot_clearance=params.foot_clearance,
        stance_foot_lock=params.stance_foot_lock,
        lock_release_s=params.lock_release_s,
        swing_clearance_m=params.swing_clearance_m,
        swing_ramp_s=params.swing_ramp_s,
    )
    return ik, ground, targets


_ROBOTS: dict[tuple[str, str], object] = {}


def _compiled(config):
    """Compiled robot, cached per worker process by config hash."""
    from crossbfm.robots.model import compile_robot

    key = (config.name, config.sha256)
    if key not in _ROBOTS:
        _ROBOTS[key] = compile_robot(config)
    return _ROBOTS[key]


class RetargetStage(Stage):
    name = "retarget"
    Params = RetargetParams
    inputs = ("ingest",)
    libraries = ("numpy", "mujoco", "mink", "daqp", "qpsolvers", "placo", "mcap", "protobuf")
    description = "retarget every clip onto every robot (mink / placo)"

    def _robots(self, params: RetargetParams) -> tuple[list, dict[str, str]]:
        """(robot configs that resolve, {robot: reason} for those left out)."""
        from crossbfm.robots.config import load_robot
        from crossbfm.robots.resolve import resolve_model

        if not params.robots:
            raise ConfigError("retarget.robots is empty; name at least one robot")
        if params.max_iterations < 1 or params.first_frame_iterations < 1:
            raise ConfigError("retarget.max_iterations and retarget.first_frame_iterations must be >= 1")
        if params.self_collision and params.backend != "mink":
            raise ConfigError(f"retarget.self_collision needs backend 'mink', got {params.backend!r}")
        if params.lock_release_s <= 0:
            raise ConfigError(f"retarget.lock_release_s must be > 0 s, got {params.lock_release_s}")
        if params.swing_clearance_m < 0 or params.swing_ramp_s <= 0:
            raise ConfigError(
                f"retarget.swing_clearance_m must be >= 0 m and retarget.swing_ramp_s > 0 s, "
                f"got {params.swing_clearance_m} and {params.swing_ramp_s}"
            )
        configs, missing = [], {}
        for name in params.robots:
            config = load_robot(name)
            try:
                resolve_model(config)
            except InputError as exc:
                if params.missing_robots == "fail":
                    raise
                missing[config.name] = str(exc)
                continue
            configs.append(config)
        if len({c.name for c in configs}) != len(configs):
            raise ConfigError(f"retarget.robots names a robot twice: {list(params.robots)}")
        if not configs:
            raise ConfigError(f"retarget: none of the robots {list(params.robots)} resolves: {missing}")
        return configs, missing

    def fingerprint(self, params: RetargetParams) -> Mapping[str, JSONValue]:
        """Each resolved robot's config and model-file hashes, and the robots left out (so editing a
        robot file, or a model appearing on ``$CROSSBFM_ROBOT_PATH``, re-runs the stage)."""
        configs, missing = self._robots(params)
        robots = {c.name: c.fingerprint() for c in configs}
        return {f"robot {name}": value for name, value in robots.items()} | {
            f"robot {name}": "left out" for name in missing
        }

    def validate(self, ctx: StageContext) -> None:
        configs, missing = self._robots(ctx.params)
        for config in configs:
            _compiled(config)  # every name in the config checked against the compiled model
        for name, reason in missing.items():
            warnings.warn(f"retarget: robot {name!r} left out: {reason}", stacklevel=2)

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        from crossbfm.datasets.catalog import read_catalog

        configs, _ = self._robots(ctx.params)
        clips = list(read_catalog(ctx.input("ingest").file(CATALOG_FILE)))
        fingerprints = {c.name: c.fingerprint() for c in configs}
        return [
            UnitSpec(
                unit_name(clip, config.name),
                reads={"ingest": (clip,)},
                fingerprint={"robot": config.name, **fingerprints[config.name]},
                labels={"clip": clip, "robot": config.name},
            )
            for clip in clips
            for config in configs
        ]

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, JSONValue]:
        from crossbfm.datasets.human_mcap import read_human_motion
        from crossbfm.datasets.robot_motion import write_robot_motion
        from crossbfm.retarget.retargeter import retarget_clip
        from crossbfm.robots.config import load_robot

        params: RetargetParams = ctx.params
        clip, robot_name = unit.labels["clip"], unit.labels["robot"]
        config = {c.name: c for c in map(load_robot, params.robots)}[robot_name]
        human = read_human_motion(ctx.input("ingest").unit_dir(clip) / HUMAN_FILE)
        ik, ground, targets = _settings(params)
        result = retarget_clip(
            human, _compiled(config), backend=params.backend, settings=ik, ground=ground, targets=targets
        )
        write_robot_motion(out_dir / MOTION_FILE, result.motion)
        return {"clip": clip, "robot": robot_name, **result.metrics}

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping[str, JSONValue]:
        configs, missing = self._robots(ctx.params)
        per_robot: dict[str, list[Mapping[str, JSONValue]]] = {}
        for record in units.values():
            per_robot.setdefault(str(record.metrics["robot"]), []).append(record.metrics)
        summary = {robot: _aggregate(rows) for robot, rows in sorted(per_robot.items())}
        metrics = {"robots": summary, "robots_left_out": missing}
        (out_dir / SUMMARY_FILE).write_text(json.dumps(metrics, indent=1, sort_keys=True) + "\n")
        records = {c.name: c.record() for c in configs if c.name in per_robot}
        (out_dir / ROBOT_CONFIGS_FILE).write_text(json.dumps(records, indent=1, sort_keys=True) + "\n")
        return metrics


def recorded_robot(retarget: StageEntry, robot: str):
    """The :class:`~crossbfm.robots.RobotConfig` ``robot`` was retargeted with, read from the path the
    retarget entry recorded and checked against its recorded sha256 (a registry name or a ``.toml``
    path given to retarget alike)."""
    from crossbfm.robots.config import load_recorded_robot

    where = f"retarget entry {retarget.key[:12]} ({retarget.path})"
    path = retarget.file(ROBOT_CONFIGS_FILE)
    if not path.is_file():
        raise InputError(f"{where}: no {ROBOT_CONFIGS_FILE}; re-run the retarget stage")
    records = json.loads(path.read_text())
    if robot not in records:
        raise ConfigError(f"{where}: robot {robot!r} was not retargeted; robots: {sorted(records)}")
    return load_recorded_robot(records[robot], where)


def _aggregate(rows: list[Mapping[str, JSONValue]]) -> dict[str, JSONValue]:
    """Frame-weighted means over clips; maxima for maxima and counts, minimum for the lowest point."""
    frames = sum(int(r["frames"]) for r in rows)
    out: dict[str, JSONValue] = {"clips": len(rows), "frames": frames}
    for key in rows[0]:
        if key in ("clip", "robot", "frames"):
            continue
        values = [r[key] for r in rows if key in r]
        if key == "joint_limit_violations":
            out[key] = int(sum(values))
        elif key in _MAX_KEYS:
            out[key] = max(values)
        elif key == "lowest_point_m":
            out[key] = min(values)
        else:
            out[key] = round(sum(float(r[key]) * int(r["frames"]) for r in rows if key in r) / frames, 6)
    return out

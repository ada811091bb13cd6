"""The embedded default corpus: procedurally animated clips on the LAFAN1 skeleton, written as BVH.

Nine behaviours (walk, run, sidestep, turn, jump, crouch, wave, dance, idle), several clips each,
named like LAFAN1 (``walk2_subject2``), 30 fps, 630 s in total by default. Every clip is a
deterministic function of ``(behaviour, take, seed)``: per-clip parameters (speed, stride,
curvature, amplitudes) are drawn from ``numpy.random.default_rng([seed, behaviour, take])``.

Motion is built by :mod:`crossbfm.datasets.synthetic_rig`: footsteps are planned explicitly (a
foot's ankle target is held still for its whole stance, lifted first and then carried during
swing), the pelvis follows a smooth path and is lowered where needed so both legs reach their
targets, legs are solved by two-bone IK and the upper body gets smooth anatomical rotations. The
result is written as a real BVH file and read back by :func:`crossbfm.datasets.bvh.load_bvh`, so
the default pipeline and LAFAN1 share one code path. Generating the default corpus takes seconds.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.ndimage import gaussian_filter1d

from crossbfm.datasets.bvh import BvhFile, format_bvh
from crossbfm.datasets.synthetic_rig import ANKLE_HEIGHT_M, PosePlan, lafan_rig, plan_to_bvh, reachable_root_height

BEHAVIOURS = ("walk", "run", "sidestep", "turn", "jump", "crouch", "wave", "dance", "idle")
SIDES = (("Left", 1.0), ("Right", -1.0))
HALF_WIDTH_M = 0.1
Path2D = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # t (n,) -> xy (n, 2), yaw (n,)


@dataclass(frozen=True)
class SyntheticCorpusConfig:
    """Size and seed of the corpus; ``duration_s`` is shared equally by all clips."""

    duration_s: float = 630.0
    clips_per_behaviour: int = 3
    seed: int = 0
    fps: float = 30.0

    def clips(self) -> list[tuple[str, str, int]]:
        """``(clip name, behaviour, take)`` in corpus order."""
        return [
            (f"{b}{take}_subject{(take - 1) % 5 + 1}", b, take)
            for b in BEHAVIOURS
            for take in range(1, self.clips_per_behaviour + 1)
        ]

    @property
    def clip_duration_s(self) -> float:
        return self.duration_s / (len(BEHAVIOURS) * self.clips_per_behaviour)


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _path(velocity_heading: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]], end_s: float) -> Path2D:
    """Integrate heading-frame velocity ``(v_forward, v_left, yaw)(t)`` into a path usable at any time."""
    grid = np.arange(-3.0, end_s + 3.0, 1 / 240)
    forward, left, yaw = velocity_heading(grid)
    vel = np.stack([forward * np.cos(yaw) - left * np.sin(yaw), forward * np.sin(yaw) + left * np.cos(yaw)], -1)
    xy = np.cumsum(vel, axis=0) / 240
    xy -= xy[np.searchsorted(grid, 0.0)]

    def at(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.stack([np.interp(t, grid, xy[:, 0]), np.interp(t, grid, xy[:, 1])], -1), np.interp(t, grid, yaw)

    return at


def _lateral(yaw: np.ndarray, offset: float) -> np.ndarray:
    return np.stack([-np.sin(yaw), np.cos(yaw)], -1) * np.asarray(offset)[..., None]


def _gait(
    t: np.ndarray, path: Path2D, period: float, duty: float, lift: float, plan: PosePlan, phase_right: float = 0.5
) -> None:
    """Footsteps along ``path``: stance centred at ``(k + phase) * period``, anchored under the hip."""
    for (side, sign), phase in zip(SIDES, (0.0, phase_right), strict=True):
        u = t / period - phase
        centre, prev = np.round(u), np.floor(u)

        def anchor(k: np.ndarray, phase: float = phase, sign: float = sign) -> tuple[np.ndarray, np.ndarray]:
            xy, yaw = path((k + phase) * period)
            return xy + _lateral(yaw, sign * HALF_WIDTH_M), yaw

        stance = np.abs(u - centre) <= duty / 2
        tau = np.clip((u - prev - duty / 2) / (1 - duty), 0, 1)
        carry = _min_jerk((tau - 0.15) / 0.7)[:, None]  # lift first, then carry
        (xy_c, yaw_c), (xy0, yaw0), (xy1, yaw1) = anchor(centre), anchor(prev), anchor(prev + 1)
        swing_xy = xy0 + carry * (xy1 - xy0)
        swing_z = ANKLE_HEIGHT_M + lift * 0.5 * (1 - np.cos(2 * np.pi * tau))
        plan.ankle_w[side] = np.concatenate(
            [np.where(stance[:, None], xy_c, swing_xy), np.where(stance, ANKLE_HEIGHT_M, swing_z)[:, None]], -1
        )
        plan.foot_yaw[side] = np.where(stance, yaw_c, yaw0 + carry[:, 0] * (yaw1 - yaw0))
        plan.foot_pitch[side] = np.where(stance, 0.0, 0.3 * np.sin(np.pi * carry[:, 0]))
        plan.contact[side] = stance


def _stand(t: np.ndarray, xy: np.ndarray, yaw: float, plan: PosePlan, half_width: float = HALF_WIDTH_M) -> None:
    for side, sign in SIDES:
        foot_xy = xy + _lateral(np.array(yaw), sign * half_width)
        plan.ankle_w[side] = np.tile(np.append(foot_xy, ANKLE_HEIGHT_M), (len(t), 1))
        plan.foot_yaw[side] = np.full(len(t), yaw)
        plan.foot_pitch[side] = np.zeros(len(t))
        plan.contact[side] = np.ones(len(t), dtype=bool)


def _empty_plan(num_frames: int) -> PosePlan:
    return PosePlan(np.zeros((num_frames, 3)), np.zeros((num_frames, 3)), {}, {}, {}, {})


def _rv(x: np.ndarray = 0.0, y: np.ndarray = 0.0, z: np.ndarray = 0.0, n: int = 1) -> np.ndarray:
    """``(n, 3)`` rotation vectors from per-axis angle arrays (broadcast)."""
    return np.stack(np.broadcast_arrays(*(np.asarray(a, dtype=float) + np.zeros(n) for a in (x, y, z))), -1)


def _locomotion(t, rng, plan, *, speed, lateral, period, duty, lift, height, lean, arm_swing, elbow, turn_rate=None):
    n = len(t)
    curve_amp, curve_period = rng.uniform(0.3, 0.8), rng.uniform(7, 12)
    yaw0 = rng.uniform(-np.pi, np.pi)

    def velocity(g):
        if turn_rate is not None:
            yaw = yaw0 + turn_rate * curve_period / (2 * np.pi) * (1 - np.cos(2 * np.pi * g / curve_period))
        else:
            yaw = yaw0 + curve_amp * np.sin(2 * np.pi * g / curve_period)
        return speed(g), lateral(g), yaw

    path = _path(velocity, t[-1])
    _gait(t, path, period, duty, lift, plan)
    xy, yaw = path(t)
    step = 2 * np.pi * t / period
    plan.root_pos_w[:, :2] = xy
    plan.root_pos_w[:, 2] = height + 0.02 * np.cos(2 * step)
    plan.root_euler_zyx[:] = np.stack(
        [yaw + 0.08 * np.sin(step), lean + 0.02 * np.cos(2 * step), 0.03 * np.sin(step)], -1
    )
    swing = arm_swing * np.sin(step)
    plan.rotvec["Spine1"] = _rv(z=-0.5 * 0.08 * np.sin(step), n=n)
    plan.rotvec["LeftArm"] = _rv(x=0.12, y=swing, n=n)
    plan.rotvec["RightArm"] = _rv(x=-0.12, y=-swing, n=n)
    plan.rotvec["LeftForeArm"] = _rv(y=-elbow - 0.3 * np.maximum(-swing, 0), n=n)
    plan.rotvec["RightForeArm"] = _rv(y=-elbow - 0.3 * np.maximum(swing, 0), n=n)


def _walk(t, rng, plan):
    v = rng.uniform(0.9, 1.3)
    _locomotion(
        t,
        rng,
        plan,
        speed=lambda g: np.full_like(g, v),
        lateral=np.zeros_like,
        period=rng.uniform(1.0, 1.15),
        duty=0.62,
        lift=0.1,
        height=0.87,
        lean=0.05,
        arm_swing=0.35,
        elbow=0.25,
    )


def _run(t, rng, plan):
    v = rng.uniform(2.0, 2.5)
    _locomotion(
        t,
        rng,
        plan,
        speed=lambda g: np.full_like(g, v),
        lateral=np.zeros_like,
        period=rng.uniform(0.66, 0.72),
        duty=0.34,
        lift=0.2,
        height=0.86,
        lean=0.18,
        arm_swing=0.7,
        elbow=1.3,
    )


def _sidestep(t, rng, plan):
    v, swap = rng.uniform(0.4, 0.6), rng.uniform(5, 7)
    _locomotion(
        t,
        rng,
        plan,
        speed=lambda g: np.full_like(g, 0.05),
        lateral=lambda g: v * np.sin(2 * np.pi * g / swap),
        period=rng.uniform(0.9, 1.0),
        duty=0.66,
        lift=0.07,
        height=0.86,
        lean=0.1,
        arm_swing=0.05,
        elbow=0.5,
    )


def _turn(t, rng, plan):
    _locomotion(
        t,
        rng,
        plan,
        speed=np.zeros_like,
        lateral=np.zeros_like,
        period=rng.uniform(0.9, 1.0),
        duty=0.66,
        lift=0.06,
        height=0.88,
        lean=0.03,
        arm_swing=0.05,
        elbow=0.3,
        turn_rate=rng.uniform(0.9, 1.3),
    )


def _standing_upper_body(t, rng, plan, arm_abduction=0.1):
    n = len(t)
    sway = 2 * np.pi * t / rng.uniform(4, 6)
    plan.rotvec["Spine"] = _rv(y=0.02 * np.sin(2 * np.pi * t / 4.0), n=n)
    plan.rotvec["Head"] = _rv(z=0.5 * np.sin(2 * np.pi * t / rng.uniform(7, 10)), y=0.1 * np.sin(sway), n=n)
    plan.rotvec["LeftArm"] = _rv(x=arm_abduction + 0.05 * np.sin(sway), n=n)
    plan.rotvec["RightArm"] = _rv(x=-arm_abduction - 0.05 * np.sin(sway), n=n)
    plan.rotvec["LeftForeArm"] = _rv(y=-0.2, n=n)
    plan.rotvec["RightForeArm"] = _rv(y=-0.2, n=n)
    return sway


def _place_standing(t, rng, plan, height, lean=0.0):
    yaw = rng.uniform(-np.pi, np.pi)
    _stand(t, np.zeros(2), yaw, plan)
    plan.root_pos_w[:, 2] = height
    plan.root_euler_zyx[:, 0] = yaw
    plan.root_euler_zyx[:, 1] = lean
    return yaw


def _idle(t, rng, plan):
    yaw = _place_standing(t, rng, plan, 0.9)
    sway = _standing_upper_body(t, rng, plan)
    plan.root_pos_w[:, :2] = _lateral(np.array(yaw), 0.03 * np.sin(sway))
    plan.root_euler_zyx[:, 2] = 0.04 * np.sin(sway)


def _crouch(t, rng, plan):
    cycle, low = rng.uniform(4.5, 5.5), rng.uniform(0.42, 0.52)
    phase = (t % cycle) / cycle
    depth = _min_jerk(phase / 0.3) - _min_jerk((phase - 0.6) / 0.3)  # down, hold, up, stand
    _place_standing(t, rng, plan, 0.9)
    _standing_upper_body(t, rng, plan)
    plan.root_pos_w[:, 2] = 0.9 - (0.9 - low) * depth
    plan.root_euler_zyx[:, 1] = 0.6 * depth
    plan.rotvec["Spine1"] = _rv(y=0.2 * depth, n=len(t))
    plan.rotvec["Head"] = _rv(y=-0.5 * depth, n=len(t))
    plan.rotvec["LeftArm"] = _rv(x=0.1, y=-1.3 * depth, n=len(t))
    plan.rotvec["RightArm"] = _rv(x=-0.1, y=-1.3 * depth, n=len(t))


def _wave(t, rng, plan):
    n, cycle = len(t), rng.uniform(5.5, 6.5)
    _place_standing(t, rng, plan, 0.9)
    _standing_upper_body(t, rng, plan)
    phase = (t % (3 * cycle)) / cycle  # 0-1 left wave, 1-2 right wave, 2-3 both arms raise
    beat = np.sin(2 * np.pi * rng.uniform(1.6, 2.2) * t)
    for side, sign, start in (("Left", 1.0, 0.0), ("Right", -1.0, 1.0)):
        wave = _min_jerk((phase - start) / 0.2) - _min_jerk((phase - start - 0.8) / 0.2)
        both = _min_jerk((phase - 2.0) / 0.4) - _min_jerk((phase - 2.6) / 0.4)
        plan.rotvec[f"{side}Arm"] = _rv(x=sign * (0.1 + 2.2 * wave + 2.6 * both), n=n)
        plan.rotvec[f"{side}ForeArm"] = _rv(y=-0.2, x=-sign * wave * (1.3 + 0.35 * beat), n=n)


def _dance(t, rng, plan):
    n, beat_s = len(t), rng.uniform(0.5, 0.6)
    radius, loop = rng.uniform(0.2, 0.4), rng.uniform(7, 10)
    _locomotion(
        t,
        rng,
        plan,
        speed=lambda g: np.full_like(g, 2 * np.pi * radius / loop),
        lateral=np.zeros_like,
        period=2 * beat_s,
        duty=0.6,
        lift=0.09,
        height=0.85,
        lean=0.05,
        arm_swing=0.0,
        elbow=0.8,
        turn_rate=np.pi / loop,
    )
    b = 2 * np.pi * t / beat_s
    plan.root_pos_w[:, 2] = 0.84 + 0.03 * np.cos(b)
    plan.root_euler_zyx[:, 2] = 0.12 * np.sin(b / 2)
    plan.rotvec["Spine1"] = _rv(z=0.35 * np.sin(b / 4), x=0.08 * np.sin(b / 2), n=n)
    plan.rotvec["Head"] = _rv(y=0.15 * np.sin(b), n=n)
    for side, sign, shift in (("Left", 1.0, 0.0), ("Right", -1.0, np.pi)):
        plan.rotvec[f"{side}Arm"] = _rv(x=sign * (1.0 + 0.8 * np.sin(b / 2 + shift)), y=-0.5 * np.cos(b / 4), n=n)
        plan.rotvec[f"{side}ForeArm"] = _rv(y=-(1.0 + 0.5 * np.sin(b + shift)), n=n)


def _jump(t, rng, plan):
    """Repeated jumps: stand, crouch, push, ballistic flight, absorb, recover."""
    n, cycle, flight = len(t), rng.uniform(2.4, 2.8), rng.uniform(0.3, 0.4)
    distance, yaw = rng.uniform(0.0, 0.5), rng.uniform(-np.pi, np.pi)
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    takeoff_v = 9.81 * flight / 2
    k, local = np.floor(t / cycle), t % cycle
    t_down, t_push, t_off = 0.5, 0.9, 1.1
    t_land, t_absorb, t_up = t_off + flight, t_off + flight + 0.35, t_off + flight + 0.9
    knots_t = [0.0, t_down, t_push, t_off, t_land, t_absorb, t_up, cycle]
    z = CubicHermiteSpline(
        knots_t, [0.9, 0.9, 0.66, 0.88, 0.88, 0.7, 0.9, 0.9], [0, 0, 0, takeoff_v, -takeoff_v, 0, 0, 0]
    )
    ballistic = (local > t_off) & (local < t_land)
    height = np.where(ballistic, 0.88 + takeoff_v * (local - t_off) - 4.905 * (local - t_off) ** 2, z(local))
    progress = _min_jerk((local - t_push) / (t_absorb - t_push))
    plan.root_pos_w[:, :2] = (k + progress)[:, None] * distance * forward
    plan.root_pos_w[:, 2] = height
    plan.root_euler_zyx[:, 0] = yaw
    depth = (0.9 - np.minimum(height, 0.9)) / 0.24
    plan.root_euler_zyx[:, 1] = 0.5 * depth
    _standing_upper_body(t, rng, plan)
    plan.rotvec["Head"] = _rv(y=-0.4 * depth, n=n)
    swing = 1.6 * _min_jerk((local - t_down) / 0.5) - 1.6 * _min_jerk((local - t_land) / 0.6)
    plan.rotvec["LeftArm"] = _rv(x=0.15, y=0.6 * depth - swing, n=n)
    plan.rotvec["RightArm"] = _rv(x=-0.15, y=0.6 * depth - swing, n=n)
    airborne = (local > t_off) & (local < t_land)
    feet_progress = k + _min_jerk(((local - t_off) / flight - 0.15) / 0.7)  # lift first, then carry
    for side, sign in SIDES:
        xy = feet_progress[:, None] * distance * forward + _lateral(np.array(yaw), sign * HALF_WIDTH_M)
        tuck = np.where(airborne, 0.75 * (height - 0.88), 0.0)
        plan.ankle_w[side] = np.concatenate([xy, (ANKLE_HEIGHT_M + tuck)[:, None]], -1)
        plan.foot_yaw[side] = np.full(n, yaw)
        plan.foot_pitch[side] = np.where(airborne, 0.2, 0.0)
        plan.contact[side] = ~airborne


_GENERATORS = {
    "walk": _walk,
    "run": _run,
    "sidestep": _sidestep,
    "turn": _turn,
    "jump": _jump,
    "crouch": _crouch,
    "wave": _wave,
    "dance": _dance,
    "idle": _idle,
}


def generate_clip(behaviour: str, take: int, config: SyntheticCorpusConfig, clip: str | None = None) -> BvhFile:
    """One clip as a LAFAN-style BVH (not yet written)."""
    if behaviour not in _GENERATORS:
        raise ValueError(f"unknown behaviour {behaviour!r}; behaviours: {list(BEHAVIOURS)}")
    rng = np.random.default_rng([config.seed, zlib.crc32(behaviour.encode()), take])
    t = np.arange(max(2, round(config.clip_duration_s * config.fps))) / config.fps
    plan = _empty_plan(len(t))
    _GENERATORS[behaviour](t, rng, plan)
    rig = lafan_rig()
    cap = reachable_root_height(rig, plan, margin_m=0.012)
    height = gaussian_filter1d(np.minimum(plan.root_pos_w[:, 2], cap), sigma=2.0, mode="nearest")
    plan.root_pos_w[:, 2] = np.minimum(height, reachable_root_height(rig, plan, margin_m=0.001))
    return plan_to_bvh(rig, plan, config.fps, source=clip or f"{behaviour}{take}")


def write_corpus(config: SyntheticCorpusConfig, folder: str | Path) -> list[Path]:
    """Write every clip as ``<folder>/<clip>.bvh`` (CRLF like LAFAN1); returns the paths in corpus order."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for clip, behaviour, take in config.clips():
        path = folder / f"{clip}.bvh"
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(format_bvh(generate_clip(behaviour, take, config, clip), newline="\r\n"))
        tmp.replace(path)
        paths.append(path)
    return paths

"""Retarget one human clip onto one robot: targets, frame-by-frame IK, ground, metrics."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from crossbfm.datasets.human import HumanMotion
from crossbfm.datasets.robot_motion import RobotMotion
from crossbfm.errors import CrossBFMError, InputError
from crossbfm.retarget.base import IKBackend, IKSettings
from crossbfm.retarget.ground import GroundSettings, analyse_human_ground, ground_heights_m
from crossbfm.retarget.metrics import quality_metrics
from crossbfm.retarget.poses import measure_frames
from crossbfm.retarget.requirements import check_retargetable
from crossbfm.retarget.slip import foot_slip_m_s, human_toe_slip_m_s
from crossbfm.retarget.targets import KEY_BODY_HUMAN, TargetSettings, build_ik_targets
from crossbfm.robots.model import RobotModel
from crossbfm.rotations import quat_difference_rotvec, vector_norm

BACKENDS = ("mink", "placo")


@dataclass(frozen=True)
class RetargetResult:
    """A retargeted clip, its quality metrics (deterministic) and its timings (not): ``ik_s``
    wall and ``ik_cpu_s`` process CPU time of the IK loop, ``post_ik_cpu_s`` CPU time of
    everything after it (kinematics, self-contacts, ground, metrics, velocities), ``total_s`` wall
    and ``total_cpu_s`` CPU time of the whole call (targets included)."""

    motion: RobotMotion
    metrics: dict
    timings_s: dict = field(default_factory=dict)
    lowest_before_ground_m: np.ndarray | None = None
    """``(T,)`` lowest collision point [m] of the IK solution before the ground shift."""
    human_foot_contact: np.ndarray | None = None
    """``(T, 2)`` the human's foot contacts."""


def make_backend(name: str, robot: RobotModel, settings: IKSettings, dt_s: float) -> IKBackend:
    if name == "mink":
        from crossbfm.retarget.mink_backend import MinkBackend

        return MinkBackend(robot, settings, dt_s)
    if name == "placo":
        from crossbfm.retarget.placo_backend import PlacoBackend

        return PlacoBackend(robot, settings, dt_s)
    raise CrossBFMError(f"unknown IK backend {name!r}; backends: {list(BACKENDS)}")


_IDLE_BACKENDS: OrderedDict[tuple, list[IKBackend]] = OrderedDict()
"""Backends that finished a clip, by (name, robot, settings, time step); most recently used last."""
_IDLE_BACKENDS_LOCK = threading.Lock()
_IDLE_BACKEND_KEYS = 4


def _take_backend(key: tuple) -> IKBackend:
    """An idle backend built for ``key`` (name, robot, settings, time step), else a new one.

    Building a backend is fixed work per clip: placo writes its kinematic model and loads it
    (~40 ms on G1, as much as ~60 frames of its IK), mink ~6 ms. ``reset`` puts a used one in the
    state of a new one (its next clip's output is byte-identical, ``tests/test_backend_pool.py``).
    Each backend serves one clip at a time: a clip takes it out of the pool and
    :func:`_return_backend` puts it back after the clip succeeds.
    """
    with _IDLE_BACKENDS_LOCK:
        idle = _IDLE_BACKENDS.get(key)
        if idle:
            return idle.pop()
    return make_backend(*key)


def _return_backend(key: tuple, solver: IKBackend) -> None:
    with _IDLE_BACKENDS_LOCK:
        _IDLE_BACKENDS.setdefault(key, []).append(solver)
        _IDLE_BACKENDS.move_to_end(key)
        while len(_IDLE_BACKENDS) > _IDLE_BACKEND_KEYS:
            _IDLE_BACKENDS.popitem(last=False)


def initial_qpos(robot: RobotModel, root_pos_w: np.ndarray, root_rot_w: np.ndarray) -> np.ndarray:
    """The standing pose moved to the root target's position and heading ``(nq,)``."""
    qpos = robot.standing_qpos.copy()
    yaw = np.arctan2(root_rot_w[1, 0], root_rot_w[0, 0])
    qpos[:3] = root_pos_w
    qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    return qpos


def retarget_clip(
    human: HumanMotion,
    robot: RobotModel,
    *,
    backend: str | IKBackend = "mink",
    settings: IKSettings | None = None,
    ground: GroundSettings | None = None,
    targets: TargetSettings | None = None,
) -> RetargetResult:
    """Retarget ``human`` onto ``robot`` with a backend name (:data:`BACKENDS`: built once per
    robot, settings and time step and reused by later clips) or an :class:`IKBackend` instance; an
    IK failure raises :class:`InputError` with clip and frame."""
    settings = settings or IKSettings()
    ground = ground or GroundSettings()
    target_settings = targets or TargetSettings()
    where = f"clip {human.clip!r} robot {robot.name!r}"
    check_retargetable(human.skeleton.joint_names, human.num_frames, where)
    started, cpu_started = time.perf_counter(), time.process_time()
    bad = ~np.all(np.isfinite(human.joint_pos_w), axis=(1, 2))
    if bad.any():
        t = int(np.argmax(bad))
        joint = human.skeleton.joint_names[int(np.argmax(~np.all(np.isfinite(human.joint_pos_w[t]), axis=1)))]
        raise InputError(f"{where}: non-finite human joint position at frame {human.start_frame + t} (joint {joint!r})")
    human_ground = analyse_human_ground(human, ground)
    targets = build_ik_targets(human, robot, human_ground, target_settings)
    pool_key = (backend, robot, settings, human.dt_s) if isinstance(backend, str) else None
    solver = _take_backend(pool_key) if pool_key else backend
    root_pair = [p.point.body for p in robot.config.ik_pairs].index(robot.config.root_body)
    solver.reset(initial_qpos(robot, targets.pos_w[0, root_pair], targets.rot_w[0, root_pair]))

    model = robot.model
    num_frames = human.num_frames
    qpos = np.empty((num_frames, model.nq))
    iterations = np.empty(num_frames, dtype=np.int64)
    ik_started, ik_cpu_started = time.perf_counter(), time.process_time()
    for t in range(num_frames):
        try:
            qpos[t], iterations[t] = solver.solve(targets.pos_w[t], targets.rot_w[t])
        except CrossBFMError as exc:
            raise InputError(f"{where}: IK failed at frame {human.start_frame + t}: {exc}") from exc
        if not np.isfinite(qpos[t]).all():
            raise InputError(f"{where}: IK diverged (non-finite qpos) at frame {human.start_frame + t}")
    ik_seconds, ik_cpu_seconds = time.perf_counter() - ik_started, time.process_time() - ik_cpu_started
    if pool_key:
        _return_backend(pool_key, solver)

    post_cpu_started = time.process_time()
    present = robot.key_present
    feet = [int(b) for b in robot.key_body_ids[[1, 5]] if b >= 0]
    measured = measure_frames(robot, qpos, robot.key_body_ids[present], robot.key_offsets_m[present], feet)
    key_pos = np.full((num_frames, 8, 3), np.nan)
    key_pos[:, present] = measured.points_w
    lowest_before = measured.lowest_z_m
    shift = ground_heights_m(human_ground, targets.scales.leg, ground) - lowest_before
    key_target = targets.scaled_joint_pos_w[:, [human.skeleton.index(n) for n in KEY_BODY_HUMAN]]
    metrics = quality_metrics(
        key_pos_w=key_pos,
        key_target_w=key_target,
        key_present=present,
        joint_pos_rad=qpos[:, robot.joint_qpos_adr],
        joint_range_rad=robot.joint_range_rad,
        joint_limited=robot.joint_limited,
        lowest_z_m=lowest_before + shift,
        human_foot_contact=human_ground.foot_contact,
        self_contacts=measured.self_contacts,
        iterations=iterations,
        ground_shift_m=shift,
        dt_s=human.dt_s,
    )
    slip = foot_slip_m_s(measured.feet, shift, human.dt_s) if feet else {}
    toes = [human.skeleton.index("LeftToe"), human.skeleton.index("RightToe")]
    leg = targets.scales.leg
    slip["human_toe_slip_m_s"] = human_toe_slip_m_s(leg * human.joint_pos_w[:, toes], leg * human_ground.floor_z_m, human.dt_s)
    metrics.update({k: round(v, 6) for k, v in slip.items()})
    metrics.update({f"scale_{k}": v for k, v in targets.scales.to_json().items()})
    qpos[:, 2] += shift
    key_pos[:, :, 2] += shift[:, None]
    qpos[:, 3:7] /= vector_norm(qpos[:, 3:7])[:, None]
    motion = RobotMotion(
        clip=human.clip,
        robot=robot.name,
        fps=human.fps,
        joint_names=robot.joint_names,
        key_present=present,
        qpos=qpos,
        qvel=finite_difference_qvel(model, qpos, human.dt_s),
        key_body_pos_w=key_pos,
        start_frame=human.start_frame,
    )
    timings = {
        "ik_s": ik_seconds,
        "ik_cpu_s": ik_cpu_seconds,
        "post_ik_cpu_s": time.process_time() - post_cpu_started,
        "total_s": time.perf_counter() - started,
        "total_cpu_s": time.process_time() - cpu_started,
    }
    return RetargetResult(motion, metrics, timings, lowest_before, human_ground.foot_contact)


def finite_difference_qvel(model, qpos: np.ndarray, dt_s: float) -> np.ndarray:
    """``(T, nv)`` central differences on the configuration manifold (one-sided at the ends).

    Bit for bit ``mj_differentiatePos`` of each frame's neighbours, vectorised over frames:
    hinge and slide joints ``(q2 - q1) / dt``, free joints the same on their position, and on free
    and ball joints' quaternions the rotation ``q1^-1 q2`` as axis times angle, over ``dt``.
    """
    import mujoco

    num_frames = len(qpos)
    qvel = np.zeros((num_frames, model.nv))
    if num_frames < 2:
        return qvel
    frames = np.arange(num_frames)
    before, after = np.maximum(frames - 1, 0), np.minimum(frames + 1, num_frames - 1)
    dt = ((after - before) * dt_s)[:, None]
    qpos1, qpos2 = qpos[before], qpos[after]
    kinds = model.jnt_type
    scalar = np.flatnonzero((kinds == mujoco.mjtJoint.mjJNT_HINGE) | (kinds == mujoco.mjtJoint.mjJNT_SLIDE))
    qpos_adr, dof_adr = model.jnt_qposadr[scalar], model.jnt_dofadr[scalar]
    qvel[:, dof_adr] = (qpos2[:, qpos_adr] - qpos1[:, qpos_adr]) / dt
    for joint in np.flatnonzero((kinds == mujoco.mjtJoint.mjJNT_FREE) | (kinds == mujoco.mjtJoint.mjJNT_BALL)):
        q, v = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
        if kinds[joint] == mujoco.mjtJoint.mjJNT_FREE:
            qvel[:, v : v + 3] = (qpos2[:, q : q + 3] - qpos1[:, q : q + 3]) / dt
            q, v = q + 3, v + 3
        qvel[:, v : v + 3] = quat_difference_rotvec(qpos2[:, q : q + 4], qpos1[:, q : q + 4]) * (1 / dt)
    return qvel

"""The post-IK pass: body and geom poses of every frame of a retargeted clip, and its self-contacts.

The poses are MuJoCo's kinematics of every frame, compiled (:func:`measured_poses`:
:mod:`crossbfm.robots.compiled_kinematics`, bit for bit ``mj_kinematics``' poses; where that
cannot be had, ``mj_kinematics`` itself in a compiled frame loop,
:func:`crossbfm.robots.mujoco_frames.kinematics_frames`). The retargeter's measures (key bodies,
lowest points, self-contacts, the feet's tracks for slip) take the poses block by block
(:func:`measure_frames`); :func:`clip_poses` gives a whole clip's poses.

Both run on the robot's measuring model (:mod:`crossbfm.robots.measuring`): its geoms are the
collision geometry alone, so the poses are those of the collision geoms (ids of
``robot.measuring.model``), at 1.13x the speed on G1.

Self-contacts are MuJoCo's ``ncon`` after ``mj_collision``. The robot's separating-plane screen
(:mod:`crossbfm.robots.separation`) first proves geom pairs apart from the poses of all frames
(G1 walking: 97 % of frames wholly, in about 6 µs a frame, against 30-50 µs for
``mj_collision``). Only the frames with unproven pairs run ``mj_collision``, in a compiled loop
(:func:`crossbfm.robots.mujoco_frames.contact_counts`), and only the geoms of those pairs collide
there: every pair left out is proven apart, so the counts are the ones ``mj_collision`` gives on
the whole model.

``mj_collision`` runs with the model's ``vis.global.bvactive`` off: that viewer flag makes every
call clear (and mark) the activity flag of every bounding-volume node of every mesh, visual ones
included (G1: 786,549 nodes), about 40 µs per call on G1 on the 2-core machine, against 7 µs for
the whole test in the standing pose; it changes no contact.
"""

from __future__ import annotations

import contextlib
import copy
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from crossbfm.retarget.slip import FootGeoms, FootTrack, has_collision_geometry
from crossbfm.robots.model import RobotModel


@dataclass(frozen=True)
class ClipPoses:
    """MuJoCo kinematics of ``T`` frames (world frame, before any ground shift) on a robot's measuring
    model (:attr:`RobotModel.measuring`).

    Attributes:
        body_xpos: ``(T, nbody, 3)`` body origins [m]; ``body_xmat`` ``(T, nbody, 9)``.
        geom_xpos: ``(T, ngeom, 3)`` origins [m] of the measuring model's geoms; ``geom_xmat`` ``(T, ngeom, 9)``.
        self_contacts: ``(T,)`` contacts per frame (``ncon`` after ``mj_collision``), or ``None``.
    """

    body_xpos: np.ndarray
    body_xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    self_contacts: np.ndarray | None

    def points_w(self, body_ids: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
        """``(T, K, 3)`` world positions of points ``offsets_m`` ``(K, 3)`` fixed in bodies ``body_ids``."""
        from crossbfm.robots.pose_loops import points_w_frames  # imports numba: only where it is used

        num_frames = len(self.body_xpos)
        points = np.empty((num_frames, len(body_ids), 3))
        rotations = np.ascontiguousarray(self.body_xmat).reshape(num_frames, -1, 3, 3)
        points_w_frames(np.ascontiguousarray(self.body_xpos), rotations, np.asarray(body_ids, np.int64), np.asarray(offsets_m, np.float64), points)
        return points


_OWN_COLLISION_MODELS: weakref.WeakKeyDictionary[RobotModel, tuple[object, threading.Lock]] = weakref.WeakKeyDictionary()
_OWN_COLLISION_MODELS_LOCK = threading.Lock()


@contextlib.contextmanager
def own_collision_model(robot: RobotModel) -> Iterator[object]:
    """A copy of the robot's measuring model whose collision bits the contact count edits, one user at
    a time: the measuring model stays as it is for anything else using it (made once per robot and
    process)."""
    with _OWN_COLLISION_MODELS_LOCK:
        if robot not in _OWN_COLLISION_MODELS:
            _OWN_COLLISION_MODELS[robot] = (copy.copy(robot.measuring.model), threading.Lock())
        model, lock = _OWN_COLLISION_MODELS[robot]
    with lock:
        yield model


@contextlib.contextmanager
def bounding_volume_marks_off(model) -> Iterator[None]:
    """``model.vis.global.bvactive`` off inside the block (restored after): no viewer marks in ``mj_collision``."""
    marks = model.vis.global_.bvactive
    model.vis.global_.bvactive = 0
    try:
        yield
    finally:
        model.vis.global_.bvactive = marks


def clip_poses(robot: RobotModel, qpos: np.ndarray, *, self_contacts: bool = True) -> ClipPoses:
    """Kinematics of ``qpos`` ``(T, nq)`` and, if ``self_contacts``, MuJoCo's contact count per frame."""
    with measuring_data(robot) as data:
        poses = measured_poses(robot, data, qpos)
        if not self_contacts:
            return poses
        screen = robot.measuring.separation
        unproven = screen.unproven_geoms(poses.geom_xpos, poses.geom_xmat) if screen is not None else None
        return replace(poses, self_contacts=self_contact_counts(robot, data, qpos, unproven))


_SPARE_DATA: weakref.WeakKeyDictionary[RobotModel, list] = weakref.WeakKeyDictionary()
_SPARE_DATA_LOCK = threading.Lock()


@contextlib.contextmanager
def measuring_data(robot: RobotModel) -> Iterator[object]:
    """An ``MjData`` of the robot's measuring model for one user at a time, kept for the next one:
    making one takes about 1 ms on G1 (its 16 MB arena), 0.2 µs a frame of the benchmark's clips
    and more on short ones. What the pass reads of it, it writes first (``qpos``, then MuJoCo's
    kinematics and contacts)."""
    import mujoco

    with _SPARE_DATA_LOCK:
        spare = _SPARE_DATA.setdefault(robot, [])
        data = spare.pop() if spare else None
    if data is None:
        data = mujoco.MjData(robot.measuring.model)
    try:
        yield data
    finally:
        with _SPARE_DATA_LOCK:
            _SPARE_DATA.setdefault(robot, []).append(data)


def measured_poses(robot: RobotModel, data, qpos: np.ndarray) -> ClipPoses:
    """The poses of ``qpos`` ``(T, nq)`` on the robot's measuring model, without self-contacts: the
    compiled kinematics (:attr:`~crossbfm.robots.measuring.MeasuringModel.kinematics`), or ``mj_kinematics`` on ``data``
    where there is none."""
    tree = robot.measuring.kinematics
    if tree is not None:
        return ClipPoses(*tree.poses(qpos), None)
    from crossbfm.robots.compiled_kinematics import POSE_FIELDS  # imports numba: only where it is used
    from crossbfm.robots.mujoco_frames import kinematics_frames

    return ClipPoses(*kinematics_frames(robot.measuring.model, data, qpos, POSE_FIELDS).values(), None)


BLOCK_FRAMES = 256
"""Frames per block of :func:`measure_frames`."""


@dataclass(frozen=True)
class FrameMeasures:
    """What the retargeter's metrics read of every frame of a motion (world frame, before any ground shift).

    Attributes:
        points_w: ``(T, K, 3)`` the points asked for.
        lowest_z_m: ``(T,)`` lowest collision point (:meth:`CollisionGeometry.lowest_point_z`).
        self_contacts: ``(T,)`` MuJoCo's contact count per frame.
        feet: one :class:`FootTrack` per foot with collision geometry, in the order asked.
    """

    points_w: np.ndarray
    lowest_z_m: np.ndarray
    self_contacts: np.ndarray
    feet: list[FootTrack]


def measure_frames(
    robot: RobotModel, qpos: np.ndarray, point_bodies: np.ndarray, point_offsets_m: np.ndarray, feet: list[int]
) -> FrameMeasures:
    """What the metrics read of motion ``qpos`` ``(T, nq)``: points ``point_offsets_m`` ``(K, 3)``
    fixed in bodies ``point_bodies``, lowest points, self-contacts and the tracks of foot bodies
    ``feet``. The same numbers as the measures on :func:`clip_poses`' arrays, computed block by
    block (:data:`BLOCK_FRAMES`), so the poses are never held for the whole clip: on a 4,918-frame
    G1 walk the pass peaks at 7 MB of arrays against 53 MB (``tracemalloc``), and the clips a
    worker retargets do not each map and clear fresh pages for them. In a warm process it is
    as fast as one block (G1 walk 14.3 against 13.2-14.7 µs a frame, best and medians of 9)."""
    with measuring_data(robot) as data:
        model, geometry, screen = robot.measuring.model, robot.measuring.collision, robot.measuring.separation
        num_frames = len(qpos)
        points_w = np.empty((num_frames, len(point_bodies), 3))
        lowest_z = np.empty(num_frames)
        unproven = np.empty((num_frames, model.ngeom), np.bool_) if screen is not None else None
        state = screen.start() if screen is not None else None
        feet = [FootGeoms.of(geometry, body) for body in feet if has_collision_geometry(geometry, body)]
        origin_xy = np.empty((len(feet), num_frames, 2))
        lowest_now = np.empty((len(feet), num_frames, 3))
        lowest_later = np.empty((len(feet), max(num_frames - 1, 0), 3))
        for start in range(0, num_frames, BLOCK_FRAMES):
            stop = min(start + BLOCK_FRAMES, num_frames)
            ahead = min(stop + 1, num_frames)  # and the next block's first frame: the feet's points one frame later
            block = measured_poses(robot, data, qpos[start:ahead])
            count = stop - start
            own = ClipPoses(block.body_xpos[:count], block.body_xmat[:count], block.geom_xpos[:count], block.geom_xmat[:count], None)
            if screen is not None:
                unproven[start:stop] = screen.unproven_geoms(own.geom_xpos, own.geom_xmat, state)
            lowest_z[start:stop] = geometry.lowest_point_z(own.geom_xpos, own.geom_xmat)
            points_w[start:stop] = own.points_w(point_bodies, point_offsets_m)
            for i, foot_geoms in enumerate(feet):
                foot = FootTrack.of(foot_geoms, block.geom_xpos, block.geom_xmat, block.body_xpos)
                origin_xy[i, start:stop] = foot.origin_xy_m[:count]
                lowest_now[i, start:stop] = foot.lowest_now_w[:count]
                lowest_later[i, start : ahead - 1] = foot.lowest_later_w
        contacts = self_contact_counts(robot, data, qpos, unproven)
    tracks = [FootTrack(*arrays) for arrays in zip(origin_xy, lowest_now, lowest_later, strict=True)]
    return FrameMeasures(points_w, lowest_z, contacts, tracks)


def self_contact_counts(robot: RobotModel, data, qpos: np.ndarray, unproven: np.ndarray | None) -> np.ndarray:
    """``(T,)`` MuJoCo's contact count of each frame of ``qpos``: ``mj_collision`` on the frames with
    geoms the separation screen left ``unproven`` ``(T, ngeom)``, those geoms alone colliding there
    (without a screen, ``None``: on every frame, every geom)."""
    from crossbfm.robots.mujoco_frames import contact_counts

    if unproven is None:
        model = robot.measuring.model
        with bounding_volume_marks_off(model):
            return contact_counts(model, data, qpos, np.arange(len(qpos)))
    with own_collision_model(robot) as partial, bounding_volume_marks_off(partial):
        return contact_counts(partial, data, qpos, np.flatnonzero(unproven.any(axis=1)), unproven)

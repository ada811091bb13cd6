"""The post-IK pass: body and geom poses of every frame of a retargeted clip, and its self-contacts.

One ``mj_kinematics`` per frame, each pose array copied into a ``(T, ...)`` array, in one
compiled loop (:func:`crossbfm.robots.mujoco_frames.kinematics_frames`); everything the metrics
read afterwards (key bodies, lowest points, slip) is numpy over all frames.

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
from dataclasses import dataclass

import numpy as np

from crossbfm.robots.model import RobotModel


@dataclass(frozen=True)
class ClipPoses:
    """MuJoCo kinematics of ``T`` frames (world frame, before any ground shift).

    Attributes:
        body_xpos: ``(T, nbody, 3)`` body origins [m]; ``body_xmat`` ``(T, nbody, 9)``.
        geom_xpos: ``(T, ngeom, 3)`` geom origins [m]; ``geom_xmat`` ``(T, ngeom, 9)``.
        self_contacts: ``(T,)`` contacts per frame (``ncon`` after ``mj_collision``), or ``None``.
    """

    body_xpos: np.ndarray
    body_xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    self_contacts: np.ndarray | None

    def points_w(self, body_ids: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
        """``(T, K, 3)`` world positions of points ``offsets_m`` ``(K, 3)`` fixed in bodies ``body_ids``."""
        rot = self.body_xmat[:, body_ids].reshape(len(self.body_xmat), -1, 3, 3)
        return self.body_xpos[:, body_ids] + np.einsum("tkij,kj->tki", rot, offsets_m)


_OWN_COLLISION_MODELS: weakref.WeakKeyDictionary[RobotModel, tuple[object, threading.Lock]] = weakref.WeakKeyDictionary()
_OWN_COLLISION_MODELS_LOCK = threading.Lock()


@contextlib.contextmanager
def own_collision_model(robot: RobotModel) -> Iterator[object]:
    """A copy of the robot's ``MjModel`` whose collision bits the contact count edits, one user at a time:
    the robot's own model stays as it is for anything else using it (made once per robot and
    process, ~0.1 s on G1)."""
    with _OWN_COLLISION_MODELS_LOCK:
        if robot not in _OWN_COLLISION_MODELS:
            _OWN_COLLISION_MODELS[robot] = (copy.copy(robot.model), threading.Lock())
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
    import mujoco

    from crossbfm.robots.mujoco_frames import contact_counts, kinematics_frames  # imports numba: only where it is used

    model = robot.model
    data = mujoco.MjData(model)
    poses = kinematics_frames(model, data, qpos, ("xpos", "xmat", "geom_xpos", "geom_xmat"))
    body_xpos, body_xmat, geom_xpos, geom_xmat = poses.values()
    if not self_contacts:
        return ClipPoses(body_xpos, body_xmat, geom_xpos, geom_xmat, None)
    screen = robot.separation
    if screen is None:
        with bounding_volume_marks_off(model):
            contacts = contact_counts(model, data, qpos, np.arange(len(qpos)))
    else:
        unproven = screen.unproven_geoms(geom_xpos, geom_xmat)
        with own_collision_model(robot) as partial, bounding_volume_marks_off(partial):
            contacts = contact_counts(partial, data, qpos, np.flatnonzero(unproven.any(axis=1)), unproven)
    return ClipPoses(body_xpos, body_xmat, geom_xpos, geom_xmat, contacts)

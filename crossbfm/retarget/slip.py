"""Foot slip of a retargeted clip, two ways, and the human toe's for scale (speeds in m/s).

* Body origin (a): horizontal speed of each foot body's origin between frames ``t`` and
  ``t + 1`` while the foot's lowest collision point is within ``near_floor_m`` of the floor on
  both frames.
* Contact point (b): horizontal speed of the foot's lowest *material* point: the point of the
  collision geometry that is lowest at ``t``, followed to ``t + 1`` on the same geom (the same
  point of the geometry, not the lowest point at ``t + 1``), while that point stays within
  ``near_floor_m`` of the floor on both frames. A foot rolling over its sole without sliding
  scores 0 here; a body-origin metric sees the roll as motion.
* Human toe: the scaled human toe joint's horizontal speed while it is within ``near_floor_m``
  of the (scaled) human floor on both frames.
* Human foot: rule (b) on the human foot as two points, toe joint and heel (the robot's figure
  follows whichever point of the sole is lowest, the toe figure only the toe).

Each figure is the mean over the qualifying (foot, frame) pairs of both feet; 0 without any.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from crossbfm.robots.geometry import _BOX, _CAPSULE, _CYLINDER, _ELLIPSOID, _MESH, _SPHERE, CollisionGeometry
from crossbfm.rotations import vector_norm

if TYPE_CHECKING:
    from crossbfm.robots.model import RobotModel

NEAR_FLOOR_M = 0.02


def lowest_local_points(geometry: CollisionGeometry, k: int, row: np.ndarray) -> np.ndarray | None:
    """``(T, 3)`` point of collision geom ``k`` (geom frame) with the least ``row @ point``: the lowest
    point when ``row`` ``(T, 3)`` holds the world z of each geom axis per frame (the extreme point
    along any direction ``-u`` given its geom-frame components); ``None`` for a plane."""
    from crossbfm.robots.pose_loops import lowest_local_points_rows  # imports numba: only where it is used

    if geometry.types[k] not in _SUPPORTED:
        return None
    points = np.empty((len(row), 3))
    start, stop = geometry.vertex_start[k], geometry.vertex_start[k + 1]
    lowest_local_points_rows(geometry.types[k], geometry.sizes[k], geometry.vertices, start, stop, np.ascontiguousarray(row, np.float64), points)
    return points


_SUPPORTED = (_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH)
"""Geom types with a lowest point: MuJoCo's primitives and meshes (not planes, height fields or SDFs)."""


def lowest_point_geoms(geometry: CollisionGeometry, body: int) -> np.ndarray:
    """Indices into ``geometry.geom_ids`` of ``body``'s collision geoms with a lowest point (:data:`_SUPPORTED`)."""
    return np.flatnonzero((geometry.geom_body == body) & np.isin(geometry.types, _SUPPORTED))


def has_collision_geometry(geometry: CollisionGeometry, body: int) -> bool:
    """Whether ``body`` has a collision geom with a lowest point (:func:`lowest_point_geoms`)."""
    return bool(lowest_point_geoms(geometry, body).size)


@dataclass(frozen=True, eq=False)
class FootGeoms:
    """One body's collision geoms with a lowest point (:func:`lowest_point_geoms`), as the compiled
    loop of :meth:`lowest_material_points_w` reads them: found once, used on every block of frames.

    Attributes:
        body: the body id; geom_ids ``(G,)`` its geoms (ids of the geometry's model).
        types, sizes: ``(G,)``, ``(G, 3)`` their kinds and sizes; vertex_start, vertex_stop ``(G,)``
            each mesh's extreme vertices in ``vertices`` (geom frames).
    """

    body: int
    geom_ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    vertex_start: np.ndarray
    vertex_stop: np.ndarray
    vertices: np.ndarray

    @classmethod
    def of(cls, geometry: CollisionGeometry, body: int) -> FootGeoms:
        """Body ``body``'s geoms in ``geometry``; a ``ValueError`` if it has none with a lowest point."""
        ks = lowest_point_geoms(geometry, body)
        if not ks.size:
            raise ValueError(f"body {body} has no collision geom with a lowest point (see has_collision_geometry)")
        return cls(
            body, geometry.geom_ids[ks], geometry.types[ks], geometry.sizes[ks], geometry.vertex_start[ks],
            geometry.vertex_start[ks + 1], geometry.vertices,
        )  # fmt: skip

    def lowest_material_points_w(self, geom_xpos: np.ndarray, geom_xmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The body's lowest collision point on each frame and the same material point one frame later.

        Args:
            geom_xpos: ``(T, ngeom, 3)``; geom_xmat: ``(T, ngeom, 9)`` (per-frame ``data.geom_*``).

        Returns:
            ``(T, 3)`` world position of the lowest point at ``t``, and ``(T - 1, 3)`` world position
            at ``t + 1`` of the point that was lowest at ``t``.
        """
        from crossbfm.robots.pose_loops import lowest_material_points_frames  # imports numba: only where it is used

        num_frames = len(geom_xpos)
        now, later = np.empty((num_frames, 3)), np.empty((max(num_frames - 1, 0), 3))
        lowest_material_points_frames(
            np.ascontiguousarray(geom_xpos, np.float64), np.ascontiguousarray(geom_xmat, np.float64).reshape(num_frames, -1, 3, 3),
            self.geom_ids, self.types, self.sizes, self.vertex_start, self.vertex_stop, self.vertices, now, later,
        )  # fmt: skip
        return now, later


def lowest_material_points_w(
    geometry: CollisionGeometry, geom_xpos: np.ndarray, geom_xmat: np.ndarray, body: int
) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`FootGeoms.lowest_material_points_w` of ``body``'s geoms in ``geometry``."""
    return FootGeoms.of(geometry, body).lowest_material_points_w(geom_xpos, geom_xmat)


def _mean_speed(step_xy_m: list[np.ndarray], keep: list[np.ndarray], dt_s: float) -> float:
    speeds = np.concatenate([vector_norm(s)[k] for s, k in zip(step_xy_m, keep, strict=True)]) / dt_s
    return float(speeds.mean()) if speeds.size else 0.0


@dataclass(frozen=True)
class FootTrack:
    """What the slip figures read of one foot over a clip (world frame, before any ground shift).

    Attributes:
        origin_xy_m: ``(T, 2)`` the foot body's origin.
        lowest_now_w: ``(T, 3)`` its lowest collision point on each frame.
        lowest_later_w: ``(T - 1, 3)`` the same material point one frame later.
    """

    origin_xy_m: np.ndarray
    lowest_now_w: np.ndarray
    lowest_later_w: np.ndarray

    @classmethod
    def of(cls, foot: FootGeoms, geom_xpos: np.ndarray, geom_xmat: np.ndarray, body_xpos: np.ndarray) -> FootTrack:
        """The track of ``foot`` from per-frame poses (``(T, ngeom, 3)``, ``(T, ngeom, 9)``, ``(T, nbody, 3)``)."""
        now, later = foot.lowest_material_points_w(geom_xpos, geom_xmat)
        return cls(body_xpos[:, foot.body, :2], now, later)


def robot_foot_slip_m_s(
    geometry: CollisionGeometry,
    geom_xpos: np.ndarray,
    geom_xmat: np.ndarray,
    body_xpos: np.ndarray,
    foot_bodies: list[int],
    ground_shift_m: np.ndarray,
    dt_s: float,
    near_floor_m: float = NEAR_FLOOR_M,
) -> dict[str, float]:
    """Body-origin (a) and contact-point (b) slip [m/s] of the robot's feet.

    Args:
        geom_xpos / geom_xmat: ``(T, ngeom, 3)`` / ``(T, ngeom, 9)`` before the ground shift.
        body_xpos: ``(T, nbody, 3)`` body origins before the ground shift.
        foot_bodies: body ids of the feet; those without collision geoms cannot touch the floor.
        ground_shift_m: ``(T,)`` vertical shift that puts the motion on the floor (z = 0).
    """
    feet = [
        FootTrack.of(FootGeoms.of(geometry, body), geom_xpos, geom_xmat, body_xpos)
        for body in foot_bodies
        if has_collision_geometry(geometry, body)
    ]
    return foot_slip_m_s(feet, ground_shift_m, dt_s, near_floor_m)


def foot_slip_m_s(feet: list[FootTrack], ground_shift_m: np.ndarray, dt_s: float, near_floor_m: float = NEAR_FLOOR_M) -> dict[str, float]:
    """Body-origin (a) and contact-point (b) slip [m/s] of the feet's tracks, with the motion
    shifted up by ``ground_shift_m`` ``(T,)`` to stand on the floor (z = 0)."""
    origin_steps, origin_keep, point_steps, point_keep = [], [], [], []
    for foot in feet:
        now, later = foot.lowest_now_w, foot.lowest_later_w
        near = now[:, 2] + ground_shift_m <= near_floor_m
        origin_steps.append(np.diff(foot.origin_xy_m, axis=0))
        origin_keep.append(near[:-1] & near[1:])
        point_steps.append(later[:, :2] - now[:-1, :2])
        point_keep.append(near[:-1] & (later[:, 2] + ground_shift_m[1:] <= near_floor_m))
    return {
        "foot_slip_body_origin_m_s": _mean_speed(origin_steps, origin_keep, dt_s),
        "foot_slip_contact_point_m_s": _mean_speed(point_steps, point_keep, dt_s),
    }


def human_foot_slip_m_s(
    points_w: np.ndarray, floor_z_m: float, dt_s: float, near_floor_m: float = NEAR_FLOOR_M
) -> float:
    """Contact-point slip (b) of the human feet [m/s]: on each frame the lowest of each foot's
    points, followed to the next frame as the same point, while it is within ``near_floor_m`` of
    the floor on both frames (the robot's rule, on a foot made of a few points).

    Args:
        points_w: ``(T, 2, P, 3)`` ``P`` points of the left/right foot (e.g. toe joint and heel),
            scaled to the robot like ``floor_z_m``.
    """
    lowest = np.argmin(points_w[:-1, :, :, 2], axis=2)  # (T - 1, 2)
    frames, sides = np.arange(len(points_w) - 1)[:, None], np.arange(2)[None]
    now = points_w[frames, sides, lowest]  # (T - 1, 2, 3)
    later = points_w[frames + 1, sides, lowest]
    near = (now[..., 2] - floor_z_m <= near_floor_m) & (later[..., 2] - floor_z_m <= near_floor_m)  # (T - 1, 2)
    steps = later[..., :2] - now[..., :2]
    return _mean_speed([steps[:, 0], steps[:, 1]], [near[:, 0], near[:, 1]], dt_s)


def human_toe_slip_m_s(toe_pos_w: np.ndarray, floor_z_m: float, dt_s: float, near_floor_m: float = NEAR_FLOOR_M) -> float:
    """Mean horizontal toe speed [m/s] while the toe is within ``near_floor_m`` of the floor on both frames.

    Args:
        toe_pos_w: ``(T, 2, 3)`` left/right toe joints (scaled to the robot, like ``floor_z_m``).
    """
    return human_foot_slip_m_s(toe_pos_w[:, :, None], floor_z_m, dt_s, near_floor_m)


def motion_foot_slip_m_s(robot: RobotModel, qpos: np.ndarray, dt_s: float, lowest_point_m: np.ndarray | None = None) -> dict[str, float]:
    """Slip (a) and (b) of a robot motion ``qpos`` ``(T, nq)``, as it
    stands or moved vertically so that its lowest collision point is at ``lowest_point_m`` ``(T,)``."""
    from crossbfm.retarget.poses import clip_poses

    poses = clip_poses(robot, qpos, self_contacts=False)
    geometry = robot.measuring.collision  # the geometry of clip_poses' geoms
    shift = np.zeros(len(qpos))
    if lowest_point_m is not None:
        shift = lowest_point_m - geometry.lowest_point_z(poses.geom_xpos, poses.geom_xmat)
    feet = [int(b) for b in robot.key_body_ids[[1, 5]] if b >= 0]
    return robot_foot_slip_m_s(geometry, poses.geom_xpos, poses.geom_xmat, poses.body_xpos, feet, shift, dt_s)

"""Compiled loops over a motion's pose arrays: lowest points, the feet's lowest material points,
points fixed in bodies. Callers: :meth:`crossbfm.robots.geometry.CollisionGeometry.lowest_point_z`,
:mod:`crossbfm.retarget.slip`, :meth:`crossbfm.retarget.poses.ClipPoses.points_w` (each imports
this module, and numba with it, only when called).

The loops run without numba's reference counting (``_nrt=False``; they allocate nothing, the
caller passes the output arrays): with it, every array handed to an inlined function is counted up
and down with atomic instructions (see :mod:`crossbfm.robots.separation`).
"""

from __future__ import annotations

import numba
import numpy as np

from crossbfm.robots.geometry import _BOUND_SLACK_M, _BOX, _CAPSULE, _CYLINDER, _ELLIPSOID, _MESH, _SPHERE

_COMPILE = {"cache": True, "_nrt": False}


@numba.njit(**_COMPILE)
def lowest_point_z_frames(
    geom_xpos, geom_xmat, geom_ids, used, kinds, sizes, vert_start, verts, probe_start, probes, reach, lowest
):  # pragma: no cover (compiled)
    """``lowest[t]``: the least world z of geoms ``geom_ids[used]`` in frame ``t`` (the search of
    :meth:`~crossbfm.robots.geometry.CollisionGeometry.lowest_point_z`, whose arrays these are)."""
    num_frames = geom_xpos.shape[0]
    for t in range(num_frames):
        low_t = np.inf
        for k in range(len(geom_ids)):  # the primitives' exact lowest points
            if not used[k]:
                continue
            g, kind = geom_ids[k], kinds[k]
            z = geom_xpos[t, g, 2]
            r0, r1, r2 = geom_xmat[t, g, 6], geom_xmat[t, g, 7], geom_xmat[t, g, 8]  # world z of each geom axis
            s0, s1, s2 = sizes[k, 0], sizes[k, 1], sizes[k, 2]
            if kind == _SPHERE:
                low = z - s0
            elif kind == _CAPSULE:
                low = z - s0 - s1 * abs(r2)
            elif kind == _ELLIPSOID:
                low = z - np.sqrt((s0 * r0) ** 2 + (s1 * r1) ** 2 + (s2 * r2) ** 2)
            elif kind == _CYLINDER:
                low = z - s1 * abs(r2) - s0 * np.sqrt(min(max(1.0 - r2 * r2, 0.0), 1.0))
            elif kind == _BOX:
                low = z - (abs(r0) * s0 + abs(r1) * s1 + abs(r2) * s2)
            else:
                continue
            low_t = min(low_t, low)
        bound = low_t  # an upper bound of the answer: any vertex is at or above its mesh's lowest point
        for k in range(len(geom_ids)):
            if used[k] and kinds[k] == _MESH:
                bound = min(
                    bound,
                    _lowest_vertex_z(geom_xpos, geom_xmat, t, geom_ids[k], probes, probe_start[k], probe_start[k + 1]),
                )
        for k in range(len(geom_ids)):
            if used[k] and kinds[k] == _MESH and geom_xpos[t, geom_ids[k], 2] - reach[k] <= bound + _BOUND_SLACK_M:
                low_t = min(
                    low_t,
                    _lowest_vertex_z(geom_xpos, geom_xmat, t, geom_ids[k], verts, vert_start[k], vert_start[k + 1]),
                )
        lowest[t] = low_t


@numba.njit(inline="always", **_COMPILE)
def _lowest_vertex_z(geom_xpos, geom_xmat, t, g, verts, start, stop):  # pragma: no cover (compiled)
    """Least world z over the rows ``start:stop`` of ``verts`` (geom ``g``'s frame) in frame ``t``."""
    r0, r1, r2 = geom_xmat[t, g, 6], geom_xmat[t, g, 7], geom_xmat[t, g, 8]
    least = np.inf
    for v in range(start, stop):
        least = min(least, r0 * verts[v, 0] + r1 * verts[v, 1] + r2 * verts[v, 2])
    return geom_xpos[t, g, 2] + least


@numba.njit(**_COMPILE)
def lowest_local_points_rows(kind, size, verts, start, stop, rows, points):  # pragma: no cover (compiled)
    """``points[t]``: :func:`_lowest_local_point` of one geom for each row ``rows[t]``."""
    for t in range(rows.shape[0]):
        points[t, 0], points[t, 1], points[t, 2] = _lowest_local_point(kind, size, verts, start, stop, rows[t, 0], rows[t, 1], rows[t, 2])


@numba.njit(inline="always", **_COMPILE)
def _lowest_local_point(kind, size, verts, start, stop, r0, r1, r2):  # pragma: no cover (compiled)
    """The point of a geom of ``kind`` and ``size`` (mesh: extreme vertices ``verts[start:stop]``)
    with the least ``r . point`` (geom frame); ``r`` = the world z of each geom axis."""
    s0, s1, s2 = size[0], size[1], size[2]
    if kind == _SPHERE:
        return -s0 * r0, -s0 * r1, -s0 * r2
    if kind == _CAPSULE:
        return -s0 * r0, -s0 * r1, -s0 * r2 - s1 * np.sign(r2)
    if kind == _ELLIPSOID:
        norm = np.sqrt((s0 * s0) * (r0 * r0) + (s1 * s1) * (r1 * r1) + (s2 * s2) * (r2 * r2))
        return -((s0 * s0) * r0) / norm, -((s1 * s1) * r1) / norm, -((s2 * s2) * r2) / norm
    if kind == _CYLINDER:
        radial = np.sqrt(r0 * r0 + r1 * r1)
        if radial > 1e-12:
            return -s0 * (r0 / radial), -s0 * (r1 / radial), -s1 * np.sign(r2)
        return 0.0, 0.0, -s1 * np.sign(r2)
    if kind == _BOX:
        return -np.sign(r0) * s0, -np.sign(r1) * s1, -np.sign(r2) * s2
    best, least = start, np.inf  # mesh
    for v in range(start, stop):
        value = r0 * verts[v, 0] + r1 * verts[v, 1] + r2 * verts[v, 2]
        if value < least:
            best, least = v, value
    return verts[best, 0], verts[best, 1], verts[best, 2]


@numba.njit(**_COMPILE)
def lowest_material_points_frames(geom_xpos, geom_xmat, geoms, kinds, sizes, starts, stops, verts, now, later):  # pragma: no cover (compiled)
    """``now[t]``: the world lowest point of ``geoms`` (one body's) in frame ``t``; ``later[t]``: the
    same point of the same geom in frame ``t + 1``."""
    for t in range(geom_xpos.shape[0]):
        best_z, best = np.inf, 0
        x = y = z = 0.0
        for i in range(len(geoms)):  # the lowest of the geoms' lowest points (the first, on a tie)
            g = geoms[i]
            lx, ly, lz = _lowest_local_point(kinds[i], sizes[i], verts, starts[i], stops[i], geom_xmat[t, g, 2, 0], geom_xmat[t, g, 2, 1], geom_xmat[t, g, 2, 2])
            low = geom_xpos[t, g, 2] + (geom_xmat[t, g, 2, 0] * lx + geom_xmat[t, g, 2, 1] * ly + geom_xmat[t, g, 2, 2] * lz)
            if low < best_z:
                best_z, best, x, y, z = low, g, lx, ly, lz
        for j in range(3):
            now[t, j] = geom_xpos[t, best, j] + (geom_xmat[t, best, j, 0] * x + geom_xmat[t, best, j, 1] * y + geom_xmat[t, best, j, 2] * z)
            if t + 1 < geom_xpos.shape[0]:
                later[t, j] = geom_xpos[t + 1, best, j] + (
                    geom_xmat[t + 1, best, j, 0] * x + geom_xmat[t + 1, best, j, 1] * y + geom_xmat[t + 1, best, j, 2] * z
                )



@numba.njit(**_COMPILE)
def points_w_frames(body_xpos, body_xmat, body_ids, offsets, points):  # pragma: no cover (compiled)
    """``points[t, k]``: the world position of ``offsets[k]`` fixed in body ``body_ids[k]`` in frame ``t``."""
    for t in range(body_xpos.shape[0]):
        for k in range(len(body_ids)):
            b = body_ids[k]
            for i in range(3):
                points[t, k, i] = body_xpos[t, b, i] + (
                    body_xmat[t, b, i, 0] * offsets[k, 0] + body_xmat[t, b, i, 1] * offsets[k, 1] + body_xmat[t, b, i, 2] * offsets[k, 2]
                )

"""The geometry a robot touches the ground with: lowest points over time.

Every body counts: its collision geoms, or, where a body has none (a forearm or a thigh drawn but
never given a collision shape), its visual geoms, so a hand pushed through the floor is seen by
the lowest point, the penetration metric and the ground shift alike. Lowest points are exact for
MuJoCo's primitives; a collision mesh is reduced to its extreme vertices along 256 evenly spread
directions (measured error under 1 mm on the G1 links, tests/test_robots.py checks it against all
vertices). A clip's lowest points are one compiled loop over its frames.
"""

from __future__ import annotations

import numpy as np


def _fibonacci_directions(count: int) -> np.ndarray:
    """``(count, 3)`` unit vectors spread evenly on the sphere."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


_DIRECTIONS = _fibonacci_directions(256)
_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 2, 3, 4, 5, 6, 7
_BOUND_SLACK_M = 1e-9
"""Rounding allowance of the test that skips a mesh on a frame (its centre minus its reach
against the bound): far above float error at robot scale, far below any gap that matters."""


VISUAL_GROUPS = 3
"""Geoms in groups ``0 .. VISUAL_GROUPS - 1`` are visual (what MuJoCo's viewer draws by default)."""


class CollisionGeometry:
    """The ground-contact geoms of a compiled model (planes excluded).

    A geom collides when its ``contype`` or ``conaffinity`` is non-zero or it is in group 3
    (Menagerie's collision group, used by models that collide through explicit pairs). Each body
    contributes its colliding geoms, or its visual geoms (groups 0-2) where it has no colliding one.

    Attributes:
        geom_ids: ``(G,)`` the geoms used; ``geom_body``, ``types`` ``(G,)`` and ``sizes`` ``(G, 3)``
            theirs (MuJoCo's body ids, geom types and sizes).
        hull_vertices: ``{k: (3, V_k)}`` the extreme vertices of each mesh ``geom_ids[k]`` (geom frame [m]);
            ``vertices`` ``(V, 3)`` all of them, geom ``k``'s in rows ``vertex_start[k]:vertex_start[k + 1]``.
        bodies_without_collision: Ids of the bodies whose visual geoms stand in (sorted).
    """

    def __init__(self, model) -> None:
        solid = model.geom_type != 0  # planes excluded
        collides = solid & ((model.geom_contype != 0) | (model.geom_conaffinity != 0) | (model.geom_group == 3))
        visual = solid & ~collides & (model.geom_group < VISUAL_GROUPS)
        colliding_bodies = set(model.geom_bodyid[collides].tolist())
        stand_in = visual & ~np.isin(model.geom_bodyid, sorted(colliding_bodies))
        self.bodies_without_collision = tuple(sorted(set(model.geom_bodyid[stand_in].tolist())))
        self.geom_ids = np.flatnonzero(collides | stand_in)
        self.geom_body = model.geom_bodyid[self.geom_ids].copy()
        self.types = model.geom_type[self.geom_ids].astype(np.int64)
        self.sizes = np.ascontiguousarray(model.geom_size[self.geom_ids], np.float64)
        self.hull_vertices: dict[int, np.ndarray] = {}
        for k, g in enumerate(self.geom_ids):
            if self.types[k] == _MESH:
                mesh = model.geom_dataid[g]
                start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
                vertices = np.asarray(model.mesh_vert[start : start + count], dtype=np.float64)
                extreme = np.unique(np.argmax(_DIRECTIONS @ vertices.T, axis=1))
                self.hull_vertices[k] = np.ascontiguousarray(vertices[extreme].T)  # (3, V)
        # per mesh, its farthest extreme vertex from the geom origin [m] (inf: not a mesh) and its extreme
        # vertices along the six axis directions (a cheap upper bound of its lowest point), rows
        # probe_start[k]:probe_start[k + 1] of one array
        verts, probes = [np.zeros((0, 3))], [np.zeros((0, 3))]
        self._reach_m = np.full(len(self.geom_ids), np.inf)
        for k, v in self.hull_vertices.items():
            self._reach_m[k] = float(np.linalg.norm(v, axis=0).max())
        for k in range(len(self.geom_ids)):
            v = self.hull_vertices.get(k, np.zeros((3, 0)))
            verts.append(v.T)
            probes.append(v[:, np.unique(np.concatenate([v.argmin(axis=1), v.argmax(axis=1)]))].T if v.size else v.T)
        self.vertex_start = np.cumsum([0] + [len(v) for v in verts[1:]]).astype(np.int64)
        self.vertices = np.ascontiguousarray(np.concatenate(verts))
        self._probe_start = np.cumsum([0] + [len(v) for v in probes[1:]]).astype(np.int64)
        self._probes = np.ascontiguousarray(np.concatenate(probes))

    def lowest_point_z(
        self, geom_xpos: np.ndarray, geom_xmat: np.ndarray, bodies: np.ndarray | None = None
    ) -> np.ndarray:
        """``(T,)`` lowest world z [m] of the ground-contact geoms (of ``bodies`` only, if given).

        A mesh's extreme vertices are searched only on the frames where the mesh could hold the
        lowest point: where its centre minus its reach (the farthest extreme vertex) is not above
        an upper bound of the answer (the primitives' exact lowest points and each mesh's lowest
        probe vertex). On the other frames it cannot be the minimum, so the result is the same
        number as searching every frame, in about a fifth of the time on a walking G1. One
        compiled loop over frames: on a retargeted G1 walk, 1.1-1.3 µs a frame against 2.0-2.3
        for numpy over all frames geom by geom (same process, best of 7); boxes and meshes may
        differ from numpy's products in the last bit (1e-17 m).

        Args:
            geom_xpos: ``(T, ngeom, 3)`` geom positions (``data.geom_xpos`` per frame).
            geom_xmat: ``(T, ngeom, 9)`` geom rotations (``data.geom_xmat`` per frame).
        """
        from crossbfm.robots.pose_loops import lowest_point_z_frames  # imports numba: only where it is used

        used = np.ones(len(self.geom_ids), np.bool_) if bodies is None else np.isin(self.geom_body, bodies)
        lowest = np.empty(len(geom_xpos))
        lowest_point_z_frames(
            np.ascontiguousarray(geom_xpos, np.float64),
            np.ascontiguousarray(geom_xmat, np.float64).reshape(len(geom_xpos), -1, 9), self.geom_ids, used, self.types,
            self.sizes, self.vertex_start, self.vertices, self._probe_start, self._probes, self._reach_m, lowest,
        )  # fmt: skip
        return lowest

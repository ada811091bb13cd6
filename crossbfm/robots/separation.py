"""Separating planes: frames of a clip proven free of self-contact without running ``mj_collision``.

A frame has no contact when every geom pair that MuJoCo's collision filters let through is
farther apart than its margin. For two convex shapes ``A`` and ``B`` any unit axis ``u`` gives a
lower bound on their distance, ``min_{b in B} u.b - max_{a in A} u.a``, from their support
functions. MuJoCo collides meshes as their convex hulls, and every primitive it collides here
(sphere, capsule, ellipsoid, cylinder, box) has a closed-form support, so the bound is on MuJoCo's
own geometry; pairs with any other geom (plane, height field, SDF) stay unproven. A pair counts as
apart only when the bound exceeds its margin by :data:`TOLERANCE_M`. What the screen cannot prove
is left to ``mj_collision``: :func:`crossbfm.retarget.poses.clip_poses` runs it on those frames
alone, with only the geoms of the unproven pairs collidable. Every pair it drops is proven apart,
so the contact counts are MuJoCo's.

Per frame and pair, cheapest test first:

1. **Bounding spheres** (``geom_rbound``, MuJoCo's first test too), in one pass over every two of
   the screen's geoms that lists the near pairs without a branch a pair. On G1's retargeted clips
   33.7 of its 579 pairs a frame are near, and the whole screen takes 0.94-0.97x the time it took
   going through the pairs one by one with a branch each.
2. **The gap last proven, less how far the two geoms can have moved since.** Each geom's travel
   is summed frame by frame in the frame of a geom on the root-most body (the whole robot's
   motion cancels): ``|dp| + rbound |dR|_F``, a bound on how far any of its points moved (the
   Frobenius norm bounds the spectral one). A pair stays proven while its last proven gap exceeds
   its threshold plus both geoms' travel since.
3. **The pair's last separating axis**, kept in the frame of its first geom (of the two, the mesh
   with more hull vertices). A retargeted clip moves little between frames, so that axis usually
   separates the pair again. Along it the first geom's support is the one kept with the axis (its
   direction in that geom's frame is the same), and the second geom is tried on its bounding box
   (``geom_aabb``), then on its shape.
4. **GJK steps** (the distance algorithm of Gilbert, Johnson and Keerthi) towards the origin on the
   pair's Minkowski difference, each costing two support calls, look for a new axis: the
   direction to the nearest point found. The search gives up after :data:`GJK_STEPS`, or
   :data:`RETRY_STEPS` for a pair that failed last time (in contact, most likely).

Mesh supports hill-climb on MuJoCo's hull graph. A climb starts at the better (along the
direction) of two vertices: the one that supported the pair last time, and the support at the
centre of the direction's cell on a cube map of :data:`CLIMB_CELLS` x :data:`CLIMB_CELLS` cells a
face, found once per mesh. The first suits the kept axis, which turns little between frames; the
second the GJK steps' new directions, which may turn far. On a convex hull a climb ends only at the
maximum, so where it starts changes how long it takes, never where it ends. Hull vertices stay in
MuJoCo's single precision (``mesh_vert``), with 32-bit graph indices: the climbs read half the memory.

Pairs are those MuJoCo's broadphase and body filters can pass: bitmasks, the same weld body, the
parent weld body, excluded body pairs. Models with explicit ``<pair>`` elements, flexes or the
contact override get no screen, and while a contact-filter callback is installed (it replaces the
bitmasks) nothing is proven.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property

import numba
import numpy as np

TOLERANCE_M = 1e-5
"""How far beyond its margin a pair must be proven apart [m], at least: ten times MuJoCo's default
``ccd_tolerance`` (ten times the model's, where that is larger), so no contact MuJoCo's convex solver
reports within its tolerance is screened out."""

GJK_STEPS = 32
"""Most GJK steps spent looking for a new separating axis of one pair in one frame."""

_GJK_PROGRESS = 1e-9
"""GJK stops when a step brings the distance bound within this fraction of the search point's norm."""

RETRY_STEPS = 6
"""GJK steps for a pair that could not be separated the last time it was tried: most likely
in contact, so its frames go to ``mj_collision`` without a long search. Every
:data:`_FULL_SEARCH_EVERY`-th failure in a row it gets the full search again, so a pair that has
come apart soon finds an axis."""

_FULL_SEARCH_EVERY = 8

CLIMB_CELLS = 8
"""Cells along each edge of a cube face in the climb-start map (6 x 8 x 8 directions a mesh):
on G1's retargeted clips the screen takes 0.85x the time of warm starts alone; 4, 16 or 32
cells a face (0.81-0.86x) are the same within the 2-core machine's noise."""

# The compiled functions run without numba's reference counting (``_nrt=False``, so they allocate
# nothing): with it, every array handed to an inlined support function was counted up and down
# with atomic instructions, 13 % of the screen's time on G1 (``perf``); without, the screen is
# 1.15-1.2x faster on G1 clips and 1.3-1.8x on T1.
#
# Rounding changes the gaps, kept supports and travel sums by ~1e-16 m a step (~1e-12 m over ten
# thousand frames) against the 1e-5 m tolerance, so sums may be reassociated
# and multiply-adds fused; no finite-math flags, and a 0/0 gives NaN (numpy's error model), which
# fails every test it reaches: a NaN anywhere leaves its pair unproven.
#
# Indices into the arrays are unsigned in the compiled loops (pairs, geoms, hull vertices and their
# graph, frame): numba wraps a negative signed index around, two or three more instructions on
# every access, and does not for an unsigned one. On G1's clips that alone makes the screen
# 1.10-1.13x faster (best of 11, alternating in one process), most of it in the hull climbs and the
# bounding-sphere pass, which by ``perf`` now take about 40 % and 25 % of the screen's time.
_FASTMATH = {"nsz", "arcp", "contract", "reassoc"}
_COMPILE = {"cache": True, "fastmath": _FASTMATH, "error_model": "numpy", "_nrt": False}

# support kinds (closed-form primitives, hull-graph meshes, vertex-list meshes, anything else)
_UNSUPPORTED, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _HULL, _VERTICES = range(8)


@dataclass(frozen=True, eq=False)
class SeparationScreen:
    """The geom pairs of one model that MuJoCo may collide, and their geometry for support functions.

    Attributes:
        pairs: ``(P, 2)`` geom ids, first the one with more hull vertices (its support along the
            pair's axis is kept).
        threshold_m: ``(P,)`` pair margin (MuJoCo's: the larger geom margin) plus the tolerance
            (:data:`TOLERANCE_M`).
        sphere_bound_sq_m2: ``(G, G)`` over the screen's geoms ``geoms``, in their order: for the
            pair of geoms ``i < j``, the square of the sum of their bounding-sphere radii plus its
            ``threshold_m`` (infinite for a pair with a plane; ``-1`` where they are no pair);
            ``pair_index`` ``(G, G)`` the pair's row of ``pairs`` (``P``: none).
        kind: ``(ngeom,)`` support kind; ``size`` ``(ngeom, 3)`` MuJoCo geom sizes [m].
        box_centre, box_half: ``(ngeom, 3)`` each geom's bounding box in its own frame (``geom_aabb``) [m].
        vert_start, vert_count: ``(ngeom,)`` a mesh geom's hull vertices in ``verts`` ``(V, 3)``
            float32 (geom frame [m]); ``neighbour_start`` ``(V + 1,)`` and ``neighbours`` list each
            vertex's hull-graph neighbours (rows of ``verts``), all unsigned (see the notes on indices).
        climb_start: ``(ngeom, 6, CLIMB_CELLS, CLIMB_CELLS)`` per hull mesh, the row of ``verts``
            that supports the mesh along the centre of each cube-map cell (:func:`_cube_cell`).
        rbound_m: ``(ngeom,)`` bounding-sphere radii about the geom origins (``geom_rbound``) [m].
        geoms: ``(G,)`` the geoms of the pairs; ``travel_frame_geom`` the one on the root-most body,
            in whose frame travel is summed.
    """

    pairs: np.ndarray
    threshold_m: np.ndarray
    sphere_bound_sq_m2: np.ndarray
    pair_index: np.ndarray
    kind: np.ndarray
    size: np.ndarray
    box_centre: np.ndarray
    box_half: np.ndarray
    vert_start: np.ndarray
    vert_count: np.ndarray
    verts: np.ndarray
    neighbour_start: np.ndarray
    neighbours: np.ndarray
    climb_start: np.ndarray
    rbound_m: np.ndarray
    geoms: np.ndarray
    travel_frame_geom: int

    @classmethod
    def of_model(cls, model) -> SeparationScreen | None:
        """The screen of a compiled ``mujoco.MjModel``; ``None`` for explicit pairs, flexes or the override."""
        import mujoco

        if model.npair or model.nflex or model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_OVERRIDE:
            return None
        pairs = collidable_pairs(model)
        tolerance = max(TOLERANCE_M, 10 * model.opt.ccd_tolerance)
        threshold = np.maximum(model.geom_margin[pairs[:, 0]], model.geom_margin[pairs[:, 1]]) + tolerance
        primitive = {
            mujoco.mjtGeom.mjGEOM_SPHERE: _SPHERE,
            mujoco.mjtGeom.mjGEOM_CAPSULE: _CAPSULE,
            mujoco.mjtGeom.mjGEOM_ELLIPSOID: _ELLIPSOID,
            mujoco.mjtGeom.mjGEOM_CYLINDER: _CYLINDER,
            mujoco.mjtGeom.mjGEOM_BOX: _BOX,
        }
        kind = np.full(model.ngeom, _UNSUPPORTED, np.int64)
        vert_start = np.zeros(model.ngeom, np.uint64)
        vert_count = np.zeros(model.ngeom, np.uint64)
        verts, degrees, neighbours = [np.zeros((0, 3), np.float32)], [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        num_verts = 0
        geoms = np.unique(pairs)  # the geoms of some pair
        for geom in geoms:
            geom_type = mujoco.mjtGeom(model.geom_type[geom])
            if geom_type in primitive:
                kind[geom] = primitive[geom_type]
            elif geom_type == mujoco.mjtGeom.mjGEOM_MESH:
                hull, degree, local = _mesh_hull(model, model.geom_dataid[geom])
                kind[geom] = _HULL if degree.any() else _VERTICES
                vert_start[geom], vert_count[geom] = num_verts, len(hull)
                verts.append(hull)
                degrees.append(degree)
                neighbours.append(local + num_verts)
                num_verts += len(hull)
        # the first geom of each pair keeps its support along the pair's axis: the one whose climb costs more
        swap = vert_count[pairs[:, 1]] > vert_count[pairs[:, 0]]
        pairs[swap] = pairs[swap][:, ::-1]
        verts = np.concatenate(verts)
        sphere_bound_sq, pair_index = _pair_tables(geoms, pairs, _sphere_bounds(model.geom_rbound, pairs, threshold))
        return cls(
            pairs=pairs,
            threshold_m=threshold,
            sphere_bound_sq_m2=sphere_bound_sq,
            pair_index=pair_index,
            kind=kind,
            size=np.array(model.geom_size, np.float64),
            box_centre=np.array(model.geom_aabb[:, :3], np.float64),
            box_half=np.array(model.geom_aabb[:, 3:], np.float64),
            vert_start=vert_start,
            vert_count=vert_count,
            verts=np.ascontiguousarray(verts),
            neighbour_start=np.concatenate([[0], np.cumsum(np.concatenate(degrees))]).astype(np.uint32),
            neighbours=np.concatenate(neighbours).astype(np.uint32),
            climb_start=_climb_starts(kind, vert_start, vert_count, verts),
            rbound_m=np.array(model.geom_rbound, np.float64),
            geoms=geoms,
            travel_frame_geom=int(min(geoms, key=lambda g: (model.geom_bodyid[g] == 0, model.geom_bodyid[g], g), default=0)),
        )

    def unproven_geoms(self, geom_xpos: np.ndarray, geom_xmat: np.ndarray, state: ScreenState | None = None) -> np.ndarray:
        """``(T, ngeom)`` bool: per frame, the geoms of the pairs the screen could not prove apart
        (a frame with none has no contact), from MuJoCo's world geom poses of every frame in order,
        ``geom_xpos`` ``(T, ngeom, 3)`` and ``geom_xmat`` ``(T, ngeom, 9)``. Every collidable geom
        while a contact-filter callback is installed: it replaces MuJoCo's bitmask filter.

        With ``state`` (from :meth:`start`, updated in place), the frames continue the ones it has
        seen: a clip screened block by block gives the same answer as in one call."""
        import mujoco

        num_frames = len(geom_xpos)
        if mujoco.get_mjcb_contactfilter() is not None:
            unproven = np.zeros((num_frames, len(self.kind)), np.bool_)
            unproven[:, self.geoms] = True
            return unproven
        state = self.start() if state is None else state
        unproven = np.zeros((num_frames, len(self.kind)), np.bool_)
        _unproven_geoms(
            np.ascontiguousarray(geom_xpos, np.float64),
            np.ascontiguousarray(geom_xmat, np.float64).reshape(num_frames, -1, 3, 3),
            *self._arguments, *(getattr(state, name) for name in _STATE_FIELDS), unproven, np.empty((4, 3)),
            np.empty((3, len(self.geoms))), np.empty(len(self.geoms) * (len(self.geoms) - 1) // 2 + 1, np.uint64),
        )  # fmt: skip
        return unproven

    @cached_property
    def _arguments(self) -> tuple:
        """What :func:`_unproven_geoms` takes of the screen, in its order (gathered once, not on every call)."""
        return (
            self.pairs.astype(np.uint64), self.threshold_m, self.sphere_bound_sq_m2, self.pair_index, self.kind, self.size, self.box_centre, self.box_half,
            self.vert_start, self.vert_count, self.verts, self.neighbour_start, self.neighbours, self.climb_start, GJK_STEPS, RETRY_STEPS,
            self.rbound_m, self.geoms.astype(np.uint64), np.uint64(self.travel_frame_geom),
        )  # fmt: skip

    def start(self) -> ScreenState:
        """The screen's state before a clip's first frame."""
        num_pairs, num_geoms = len(self.pairs), len(self.kind)
        return ScreenState(
            axis_local=np.zeros((num_pairs, 3)),
            warm=self.vert_start[self.pairs].copy(),
            support_a=np.zeros(num_pairs),
            failures=np.zeros(num_pairs, np.int64),
            near_frame=np.full(num_pairs, -2, np.int64),
            travel_m=np.zeros(num_geoms),
            proven_base_m=np.full(num_pairs, -np.inf),
            last_pos=np.zeros((num_geoms, 3)),
            last_rot=np.zeros((num_geoms, 3, 3)),
            frames_seen=np.zeros(1, np.int64),
        )


@dataclass(frozen=True)
class ScreenState:
    """What the screen carries from frame to frame (arrays updated in place).

    Attributes:
        axis_local: ``(P, 3)`` each pair's last separating axis in its first geom's frame (zero: none).
        warm: ``(P, 2)`` hull vertex each geom's support climb starts from.
        support_a: ``(P,)`` the first geom's support along the kept axis [m].
        failures: ``(P,)`` frames in a row the pair was not proven apart.
        near_frame: ``(P,)`` the last frame (counted from the clip's first) the pair's bounding
            spheres were near; where that is not the frame before, the pair was proven apart
            there, so its failures start again from zero.
        travel_m: ``(ngeom,)`` each geom's travel bound since the first frame [m].
        proven_base_m: ``(P,)`` last proven gap plus both geoms' travel then [m].
        last_pos, last_rot: ``(ngeom, 3)``, ``(ngeom, 3, 3)`` the last frame's geom poses in the
            travel frame geom's frame.
        frames_seen: ``(1,)`` frames screened so far.
    """

    axis_local: np.ndarray
    warm: np.ndarray
    support_a: np.ndarray
    failures: np.ndarray
    near_frame: np.ndarray
    travel_m: np.ndarray
    proven_base_m: np.ndarray
    last_pos: np.ndarray
    last_rot: np.ndarray
    frames_seen: np.ndarray


_STATE_FIELDS = tuple(f.name for f in fields(ScreenState))
"""The state arrays, in :func:`_unproven_geoms`' order."""


def collidable_pairs(model) -> np.ndarray:
    """``(P, 2)`` geom pairs (ascending ids) that MuJoCo's filters let through to the bounding-sphere
    test: collidable geoms on different weld bodies, compatible ``contype``/``conaffinity`` bits,
    neither weld body the other's weld parent (unless ``filterparent`` is disabled; the world is
    nobody's parent here), and their body pair not excluded."""
    import mujoco

    geoms = np.flatnonzero((model.geom_contype | model.geom_conaffinity) != 0)
    first, second = np.triu_indices(len(geoms), k=1)
    geom1, geom2 = geoms[first], geoms[second]
    body1, body2 = model.geom_bodyid[geom1], model.geom_bodyid[geom2]
    weld = model.body_weldid
    weld_parent = weld[model.body_parentid[weld]]
    weld1, weld2 = weld[body1], weld[body2]
    keep = weld1 != weld2
    keep &= ((model.geom_contype[geom1] & model.geom_conaffinity[geom2]) | (model.geom_contype[geom2] & model.geom_conaffinity[geom1])) != 0  # fmt: skip
    if not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT:
        parent = (weld1 == weld_parent[weld2]) | (weld2 == weld_parent[weld1])
        keep &= ~(parent & (weld1 != 0) & (weld2 != 0))
    signature = (np.minimum(body1, body2).astype(np.int64) << 16) + np.maximum(body1, body2)
    keep &= ~np.isin(signature, np.asarray(model.exclude_signature[: model.nexclude], np.int64))
    return np.stack([geom1[keep], geom2[keep]], axis=1).astype(np.int64)


def _sphere_bounds(rbound_m: np.ndarray, pairs: np.ndarray, threshold_m: np.ndarray) -> np.ndarray:
    """``(P,)`` the centre distance beyond which a pair's bounding spheres (``geom_rbound``) are
    apart by more than ``threshold_m``; infinite for a pair with a geom of radius zero, which MuJoCo
    gives a plane (unbounded: it skips the sphere test there, and so does the screen)."""
    first, second = rbound_m[pairs[:, 0]], rbound_m[pairs[:, 1]]
    return np.where((first > 0) & (second > 0), first + second + threshold_m, np.inf)


def _pair_tables(geoms: np.ndarray, pairs: np.ndarray, sphere_bound_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(G, G)`` each, over ``geoms`` ``(G,)``: the squared sphere bound of pair ``pairs[p]``
    (``-1`` where two geoms make no pair) and ``p`` (``P``, the number of pairs), at ``[i, j]`` for ``i < j``."""
    local = np.searchsorted(geoms, pairs)  # geoms is sorted (np.unique)
    first, second = local.min(axis=1), local.max(axis=1)
    bound_sq = np.full((len(geoms), len(geoms)), -1.0)
    pair_index = np.full((len(geoms), len(geoms)), len(pairs), np.uint64)
    bound_sq[first, second] = sphere_bound_m**2
    pair_index[first, second] = np.arange(len(pairs))
    return bound_sq, pair_index


def _mesh_hull(model, mesh: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh's hull vertices ``(H, 3)`` float32 (geom frame [m]), each one's number of hull-graph
    neighbours ``(H,)`` and the neighbours in order (hull-vertex indices), from MuJoCo's
    ``mesh_graph``; all its vertices and no neighbours where MuJoCo keeps no graph."""
    start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    vert = np.asarray(model.mesh_vert[start : start + count], np.float32)
    graph_adr = model.mesh_graphadr[mesh]
    if graph_adr < 0:
        return vert, np.zeros(count, np.int64), np.zeros(0, np.int64)
    # layout: numvert, numface, vert_edgeadr[numvert], vert_globalid[numvert],
    # edge_localid[numvert + 3 numface] (each vertex's neighbours, then -1), face_globalid[3 numface]
    num_vert, num_face = int(model.mesh_graph[graph_adr]), int(model.mesh_graph[graph_adr + 1])
    graph = np.asarray(model.mesh_graph[graph_adr + 2 : graph_adr + 2 + 3 * num_vert + 3 * num_face], np.int64)
    edge_adr, global_id, edges = graph[:num_vert], graph[num_vert : 2 * num_vert], graph[2 * num_vert :]
    ends = np.flatnonzero(edges < 0)
    if len(ends) != num_vert or not np.array_equal(edge_adr, np.concatenate([[0], ends[:-1] + 1])):
        raise RuntimeError(f"mesh {mesh}: MuJoCo's hull graph is not laid out as this module reads it")
    return vert[global_id], ends - edge_adr, edges[edges >= 0]


def _cube_cell_centres() -> np.ndarray:
    """``(6, CLIMB_CELLS, CLIMB_CELLS, 3)`` the (unnormalised) centre direction of each cube-map
    cell, laid out as :func:`_cube_cell` reads a direction."""
    centre = (np.arange(CLIMB_CELLS) + 0.5) / CLIMB_CELLS * 2.0 - 1.0
    first, second = np.meshgrid(centre, centre, indexing="ij")
    one = np.ones_like(first)
    return np.stack(
        [np.stack(axes, axis=-1) for axes in (
            (one, first, second), (-one, first, second), (first, one, second),
            (first, -one, second), (first, second, one), (first, second, -one),
        )]
    )  # fmt: skip


def _climb_starts(kind: np.ndarray, vert_start: np.ndarray, vert_count: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """``(ngeom, 6, CLIMB_CELLS, CLIMB_CELLS)`` uint32: for each hull mesh, the row of ``verts`` that
    supports it along each cube-map cell's centre direction (zero for the other geoms)."""
    centres = _cube_cell_centres().reshape(-1, 3)
    starts = np.zeros((len(kind), 6, CLIMB_CELLS, CLIMB_CELLS), np.uint32)
    for geom in np.flatnonzero(kind == _HULL):
        hull = verts[vert_start[geom] : vert_start[geom] + vert_count[geom]].astype(np.float64)
        starts[geom] = (int(vert_start[geom]) + np.argmax(centres @ hull.T, axis=1)).reshape(6, CLIMB_CELLS, CLIMB_CELLS)
    return starts


@numba.njit(inline="always", **_COMPILE)
def _cube_cell(wx, wy, wz, cells):
    """The cube-map cell ``(face, i, j)`` of direction ``w``: the face of its largest component
    (+x, -x, +y, -y, +z, -z), and the other two components over that one, each in ``[-1, 1]``,
    cut into ``cells``. Any cell for a direction with a NaN."""
    ax, ay, az = abs(wx), abs(wy), abs(wz)
    if ax >= ay and ax >= az:
        face, first, second, largest = (0 if wx > 0 else 1), wy, wz, ax
    elif ay >= az:
        face, first, second, largest = (2 if wy > 0 else 3), wx, wz, ay
    else:
        face, first, second, largest = (4 if wz > 0 else 5), wx, wy, az
    i = (first / largest + 1.0) * 0.5 * cells
    j = (second / largest + 1.0) * 0.5 * cells
    i = min(i, cells - 1.0) if i >= 0.0 else 0.0  # NaN fails the test: cell 0
    j = min(j, cells - 1.0) if j >= 0.0 else 0.0
    return face, int(i), int(j)


@numba.njit(inline="always", **_COMPILE)
def _support(geom, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, wx, wy, wz, warm):
    """Support point (geom frame) of ``geom`` in direction ``w`` (geom frame, unit) and the vertex it
    ends on (meshes; ``warm`` otherwise). Hull meshes hill-climb from vertex ``warm`` or from the
    support at the centre of ``w``'s cube-map cell (``climb_start``), whichever lies further along ``w``."""
    k = kind[geom]
    r = size[geom, 0]
    if k == _SPHERE:
        return r * wx, r * wy, r * wz, warm
    if k == _CAPSULE:
        z = size[geom, 1] if wz >= 0 else -size[geom, 1]
        return r * wx, r * wy, z + r * wz, warm
    if k == _ELLIPSOID:
        sx, sy, sz = size[geom, 0] * wx, size[geom, 1] * wy, size[geom, 2] * wz
        norm = np.sqrt(sx * sx + sy * sy + sz * sz)
        return size[geom, 0] * sx / norm, size[geom, 1] * sy / norm, size[geom, 2] * sz / norm, warm
    if k == _CYLINDER:
        z = size[geom, 1] if wz >= 0 else -size[geom, 1]
        radial = np.sqrt(wx * wx + wy * wy)
        if radial == 0.0:
            return 0.0, 0.0, z, warm
        return r * wx / radial, r * wy / radial, z, warm
    if k == _BOX:
        x = size[geom, 0] if wx >= 0 else -size[geom, 0]
        y = size[geom, 1] if wy >= 0 else -size[geom, 1]
        z = size[geom, 2] if wz >= 0 else -size[geom, 2]
        return x, y, z, warm
    best = np.uint64(warm)
    best_value = verts[best, 0] * wx + verts[best, 1] * wy + verts[best, 2] * wz
    if k == _VERTICES:
        for v in range(vert_start[geom], vert_start[geom] + vert_count[geom]):
            value = verts[v, 0] * wx + verts[v, 1] * wy + verts[v, 2] * wz
            if value > best_value:
                best, best_value = v, value
        return verts[best, 0], verts[best, 1], verts[best, 2], best
    face, i, j = _cube_cell(wx, wy, wz, climb_start.shape[2])
    start = climb_start[geom, face, i, j]
    value = verts[start, 0] * wx + verts[start, 1] * wy + verts[start, 2] * wz
    if value > best_value:
        best, best_value = start, value
    climbing = True
    while climbing:
        climbing = False
        for e in range(np.uint64(neighbour_start[best]), np.uint64(neighbour_start[best + np.uint64(1)])):
            v = neighbours[e]
            value = verts[v, 0] * wx + verts[v, 1] * wy + verts[v, 2] * wz
            if value > best_value:
                best, best_value, climbing = v, value, True
    return verts[best, 0], verts[best, 1], verts[best, 2], best


@numba.njit(inline="always", **_COMPILE)
def _world_support(
    geom_xpos, geom_xmat, t, geom, ux, uy, uz, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, warm
):
    """World support point of ``geom`` in frame ``t`` in world direction ``u``, and the vertex it ends on."""
    wx, wy, wz = _rotate_back(geom_xmat, t, geom, ux, uy, uz)
    x, y, z, vertex = _support(geom, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, wx, wy, wz, warm)
    x, y, z = _rotate(geom_xmat, t, geom, x, y, z)
    return geom_xpos[t, geom, 0] + x, geom_xpos[t, geom, 1] + y, geom_xpos[t, geom, 2] + z, vertex


@numba.njit(inline="always", **_COMPILE)
def _rotate(geom_xmat, t, geom, x, y, z):
    """``xmat @ (x, y, z)``: a geom-frame vector in world coordinates."""
    rot = geom_xmat
    return (
        rot[t, geom, 0, 0] * x + rot[t, geom, 0, 1] * y + rot[t, geom, 0, 2] * z,
        rot[t, geom, 1, 0] * x + rot[t, geom, 1, 1] * y + rot[t, geom, 1, 2] * z,
        rot[t, geom, 2, 0] * x + rot[t, geom, 2, 1] * y + rot[t, geom, 2, 2] * z,
    )


@numba.njit(inline="always", **_COMPILE)
def _rotate_back(geom_xmat, t, geom, x, y, z):
    """``xmat.T @ (x, y, z)``: a world vector in the geom's frame."""
    rot = geom_xmat
    return (
        rot[t, geom, 0, 0] * x + rot[t, geom, 1, 0] * y + rot[t, geom, 2, 0] * z,
        rot[t, geom, 0, 1] * x + rot[t, geom, 1, 1] * y + rot[t, geom, 2, 1] * z,
        rot[t, geom, 0, 2] * x + rot[t, geom, 1, 2] * y + rot[t, geom, 2, 2] * z,
    )


@numba.njit(**_COMPILE)
def _unproven_geoms(
    geom_xpos, geom_xmat, pairs, threshold, sphere_bound_sq, pair_index, kind, size, box_centre, box_half, vert_start,
    vert_count, verts, neighbour_start, neighbours, climb_start, max_steps, retry_steps, rbound, geoms, frame_geom, axis_local,
    warm, support_a, failures, near_frame, travel, proven_base, last_pos, last_rot, frames_seen, unproven, simplex, centres, near,
):
    """The screen over frames in order (see the module notes): marks in ``unproven`` ``(T, ngeom)``
    (all false before) the geoms of the pairs it could not prove apart. The state arrays
    (:class:`ScreenState`) carry from frame to frame; ``simplex`` ``(4, 3)``, ``centres``
    ``(3, G)`` and ``near`` ``(G (G - 1) / 2 + 1,)`` are scratch."""
    num_frames, num_geoms, num_pairs = np.uint64(geom_xpos.shape[0]), np.uint64(geoms.shape[0]), np.uint64(pairs.shape[0])
    r = frame_geom
    for t in range(num_frames):
        moving = frames_seen[0] > 0 or t > 0
        for g in geoms:
            # pose in the frame geom's frame: R_r^T (p - p_r), R_r^T R
            px = geom_xpos[t, g, 0] - geom_xpos[t, r, 0]
            py = geom_xpos[t, g, 1] - geom_xpos[t, r, 1]
            pz = geom_xpos[t, g, 2] - geom_xpos[t, r, 2]
            qx, qy, qz = _rotate_back(geom_xmat, t, r, px, py, pz)
            moved = 0.0
            turned = 0.0
            if moving:
                moved = (qx - last_pos[g, 0]) ** 2 + (qy - last_pos[g, 1]) ** 2 + (qz - last_pos[g, 2]) ** 2
            last_pos[g, 0], last_pos[g, 1], last_pos[g, 2] = qx, qy, qz
            for j in range(3):
                cx, cy, cz = _rotate_back(geom_xmat, t, r, geom_xmat[t, g, 0, j], geom_xmat[t, g, 1, j], geom_xmat[t, g, 2, j])
                if moving:
                    turned += (cx - last_rot[g, 0, j]) ** 2 + (cy - last_rot[g, 1, j]) ** 2 + (cz - last_rot[g, 2, j]) ** 2
                last_rot[g, 0, j], last_rot[g, 1, j], last_rot[g, 2, j] = cx, cy, cz
            travel[g] += np.sqrt(moved) + rbound[g] * np.sqrt(turned)
        for i in range(num_geoms):
            centres[0, i], centres[1, i], centres[2, i] = geom_xpos[t, geoms[i], 0], geom_xpos[t, geoms[i], 1], geom_xpos[t, geoms[i], 2]
        num_near = np.uint64(0)  # the near pairs, listed without a branch: the next entry is written, then kept or not
        for i in range(num_geoms):
            xi, yi, zi = centres[0, i], centres[1, i], centres[2, i]  # read once: the stores below could alias them
            for j in range(i + np.uint64(1), num_geoms):
                dx, dy, dz = centres[0, j] - xi, centres[1, j] - yi, centres[2, j] - zi
                near[num_near] = pair_index[i, j]
                num_near += np.uint64(not dx * dx + dy * dy + dz * dz > sphere_bound_sq[i, j])  # a NaN is near
        now = frames_seen[0] + np.int64(t)
        for k in range(num_near):
            p = near[k]
            if p == num_pairs:
                continue  # two geoms of no pair, near only through a NaN
            if near_frame[p] != now - 1:
                failures[p] = 0  # proven apart by the spheres on the frame before
            near_frame[p] = now
            a, b = pairs[p, 0], pairs[p, 1]
            dx = geom_xpos[t, b, 0] - geom_xpos[t, a, 0]
            dy = geom_xpos[t, b, 1] - geom_xpos[t, a, 1]
            dz = geom_xpos[t, b, 2] - geom_xpos[t, a, 2]
            if kind[a] == _UNSUPPORTED or kind[b] == _UNSUPPORTED:
                unproven[t, a] = unproven[t, b] = True
                continue
            if proven_base[p] - travel[a] - travel[b] > threshold[p]:
                failures[p] = 0
                continue
            kept = not (axis_local[p, 0] == 0.0 and axis_local[p, 1] == 0.0 and axis_local[p, 2] == 0.0)
            if kept:
                ux, uy, uz = _rotate(geom_xmat, t, a, axis_local[p, 0], axis_local[p, 1], axis_local[p, 2])
            else:
                ux, uy, uz = dx, dy, dz
            separated = False
            num_simplex = 0
            for step in range(1 + (retry_steps if failures[p] % _FULL_SEARCH_EVERY else max_steps)):
                norm = np.sqrt(ux * ux + uy * uy + uz * uz)
                if norm <= threshold[p]:
                    break  # the pair is within its threshold, or the search point reached it
                ux, uy, uz = ux / norm, uy / norm, uz / norm
                if step == 0 and kept:
                    # the kept axis is fixed in a's frame, so a's support along it is the one kept
                    top_a = ux * geom_xpos[t, a, 0] + uy * geom_xpos[t, a, 1] + uz * geom_xpos[t, a, 2] + support_a[p]
                    gap = _box_bottom(geom_xpos, geom_xmat, t, b, ux, uy, uz, box_centre, box_half) - top_a
                    if gap > threshold[p]:
                        separated = True  # b's bounding box already lies beyond a along the axis
                        break
                    bx, by, bz, warm[p, 1] = _world_support(
                        geom_xpos, geom_xmat, t, b, -ux, -uy, -uz, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, warm[p, 1]
                    )
                    gap = ux * bx + uy * by + uz * bz - top_a
                    if gap > threshold[p]:
                        separated = True
                        break
                    ax, ay, az, warm[p, 0] = _world_support(
                        geom_xpos, geom_xmat, t, a, ux, uy, uz, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, warm[p, 0]
                    )
                else:
                    ax, ay, az, warm[p, 0] = _world_support(
                        geom_xpos, geom_xmat, t, a, ux, uy, uz, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, warm[p, 0]
                    )
                    bx, by, bz, warm[p, 1] = _world_support(
                        geom_xpos, geom_xmat, t, b, -ux, -uy, -uz, kind, size, vert_start, vert_count, verts, neighbour_start, neighbours, climb_start, warm[p, 1]
                    )
                    gap = ux * (bx - ax) + uy * (by - ay) + uz * (bz - az)
                    if gap > threshold[p]:
                        separated = True
                        kept = False  # a new axis, and a's support along it
                        break
                sx, sy, sz = bx - ax, by - ay, bz - az
                if step > 0 and norm - ux * sx - uy * sy - uz * sz <= _GJK_PROGRESS * norm:
                    break  # converged: the pair is this close
                # GJK: the point of the Minkowski difference B - A nearest the origin, on the simplex
                simplex[num_simplex, 0], simplex[num_simplex, 1], simplex[num_simplex, 2] = sx, sy, sz
                ux, uy, uz, num_simplex = _nearest_on_simplex(simplex, num_simplex + 1)
            failures[p] = 0 if separated else failures[p] + 1
            if not separated:
                unproven[t, a] = unproven[t, b] = True
                continue
            proven_base[p] = gap + travel[a] + travel[b]
            if not kept:
                axis_local[p, 0], axis_local[p, 1], axis_local[p, 2] = _rotate_back(geom_xmat, t, a, ux, uy, uz)
                support_a[p] = ux * (ax - geom_xpos[t, a, 0]) + uy * (ay - geom_xpos[t, a, 1]) + uz * (az - geom_xpos[t, a, 2])
    frames_seen[0] += np.int64(num_frames)


@numba.njit(**_COMPILE)
def _nearest_on_simplex(simplex, count):
    """Point of the simplex ``simplex[:count]`` (1-4 points) nearest the origin, and the number of
    points of the smallest face holding it, which are moved to the front of ``simplex``. The origin
    itself (count 4) where a tetrahedron holds it: the shapes overlap."""
    if count == 1:
        return simplex[0, 0], simplex[0, 1], simplex[0, 2], 1
    if count == 2:
        x, y, z, i, j, k, kept = _segment_nearest(simplex, 0, 1)
    elif count == 3:
        x, y, z, i, j, k, kept = _triangle_nearest(simplex, 0, 1, 2)
    else:
        x = y = z = 0.0
        i = j = k = kept = 0
        best = np.inf
        for face in range(4):
            f0, f1, f2, opposite = _TETRAHEDRON_FACES[face]
            e1x, e1y, e1z = simplex[f1, 0] - simplex[f0, 0], simplex[f1, 1] - simplex[f0, 1], simplex[f1, 2] - simplex[f0, 2]
            e2x, e2y, e2z = simplex[f2, 0] - simplex[f0, 0], simplex[f2, 1] - simplex[f0, 1], simplex[f2, 2] - simplex[f0, 2]
            nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
            origin_side = -(nx * simplex[f0, 0] + ny * simplex[f0, 1] + nz * simplex[f0, 2])
            opposite_side = (
                nx * (simplex[opposite, 0] - simplex[f0, 0])
                + ny * (simplex[opposite, 1] - simplex[f0, 1])
                + nz * (simplex[opposite, 2] - simplex[f0, 2])
            )
            if origin_side * opposite_side >= 0.0:
                continue  # the origin is on the tetrahedron's side of this face
            fx, fy, fz, fi, fj, fk, face_kept = _triangle_nearest(simplex, f0, f1, f2)
            if fx * fx + fy * fy + fz * fz < best:
                best = fx * fx + fy * fy + fz * fz
                x, y, z, i, j, k, kept = fx, fy, fz, fi, fj, fk, face_kept
        if kept == 0:
            return 0.0, 0.0, 0.0, 4
    # move the kept points to the front (read all first: the rows may overlap)
    p0x, p0y, p0z = simplex[i, 0], simplex[i, 1], simplex[i, 2]
    p1x, p1y, p1z = simplex[j, 0], simplex[j, 1], simplex[j, 2]
    p2x, p2y, p2z = simplex[k, 0], simplex[k, 1], simplex[k, 2]
    simplex[0, 0], simplex[0, 1], simplex[0, 2] = p0x, p0y, p0z
    simplex[1, 0], simplex[1, 1], simplex[1, 2] = p1x, p1y, p1z
    simplex[2, 0], simplex[2, 1], simplex[2, 2] = p2x, p2y, p2z
    return x, y, z, kept


_TETRAHEDRON_FACES = ((0, 1, 2, 3), (0, 1, 3, 2), (0, 2, 3, 1), (1, 2, 3, 0))
"""Each face of a tetrahedron's points 0-3, and the point opposite it."""


@numba.njit(inline="always", **_COMPILE)
def _segment_nearest(simplex, i, j):
    """Point of segment ``simplex[i]``-``simplex[j]`` nearest the origin, the points of the face
    holding it (padded with the last) and their number."""
    ex, ey, ez = simplex[j, 0] - simplex[i, 0], simplex[j, 1] - simplex[i, 1], simplex[j, 2] - simplex[i, 2]
    length_sq = ex * ex + ey * ey + ez * ez
    along = -(simplex[i, 0] * ex + simplex[i, 1] * ey + simplex[i, 2] * ez)
    if along <= 0.0 or length_sq == 0.0:
        return simplex[i, 0], simplex[i, 1], simplex[i, 2], i, i, i, 1
    if along >= length_sq:
        return simplex[j, 0], simplex[j, 1], simplex[j, 2], j, j, j, 1
    f = along / length_sq
    return simplex[i, 0] + f * ex, simplex[i, 1] + f * ey, simplex[i, 2] + f * ez, i, j, j, 2


@numba.njit(**_COMPILE)
def _triangle_nearest(simplex, i, j, k):
    """Point of triangle ``simplex[i, j, k]`` nearest the origin, the points of the face holding it
    (a vertex, an edge or the triangle; padded with the last) and their number: the Voronoi
    regions of the vertices, then the edges, then the inside."""
    ax, ay, az = simplex[i, 0], simplex[i, 1], simplex[i, 2]
    abx, aby, abz = simplex[j, 0] - ax, simplex[j, 1] - ay, simplex[j, 2] - az
    acx, acy, acz = simplex[k, 0] - ax, simplex[k, 1] - ay, simplex[k, 2] - az
    d1 = -(abx * ax + aby * ay + abz * az)
    d2 = -(acx * ax + acy * ay + acz * az)
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, i, i, i, 1
    bx, by, bz = simplex[j, 0], simplex[j, 1], simplex[j, 2]
    d3 = -(abx * bx + aby * by + abz * bz)
    d4 = -(acx * bx + acy * by + acz * bz)
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz, j, j, j, 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        f = d1 / (d1 - d3)
        return ax + f * abx, ay + f * aby, az + f * abz, i, j, j, 2
    cx, cy, cz = simplex[k, 0], simplex[k, 1], simplex[k, 2]
    d5 = -(abx * cx + aby * cy + abz * cz)
    d6 = -(acx * cx + acy * cy + acz * cz)
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz, k, k, k, 1
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        f = d2 / (d2 - d6)
        return ax + f * acx, ay + f * acy, az + f * acz, i, k, k, 2
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        f = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return bx + f * (cx - bx), by + f * (cy - by), bz + f * (cz - bz), j, k, k, 2
    total = va + vb + vc
    if total == 0.0:  # degenerate (collinear) triangle: its first edge
        return _segment_nearest(simplex, i, j)
    v, w = vb / total, vc / total
    return ax + v * abx + w * acx, ay + v * aby + w * acy, az + v * abz + w * acz, i, j, k, 3


@numba.njit(inline="always", **_COMPILE)
def _box_bottom(geom_xpos, geom_xmat, t, b, ux, uy, uz, box_centre, box_half):
    """Least ``u.x`` over geom ``b``'s bounding box (``geom_aabb``, in its frame) in frame ``t``, for world unit axis ``u``."""
    wx, wy, wz = _rotate_back(geom_xmat, t, b, ux, uy, uz)
    bottom = ux * geom_xpos[t, b, 0] + uy * geom_xpos[t, b, 1] + uz * geom_xpos[t, b, 2]
    bottom += wx * box_centre[b, 0] + wy * box_centre[b, 1] + wz * box_centre[b, 2]
    return bottom - (abs(wx) * box_half[b, 0] + abs(wy) * box_half[b, 1] + abs(wz) * box_half[b, 2])

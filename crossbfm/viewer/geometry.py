"""A robot's visual geometry from its compiled MuJoCo model, as rerun archetypes.

Each visual geom (MuJoCo groups 0-2, the ones MuJoCo's own viewer shows, alpha > 0) becomes one
static entity under its body's entity, carrying the geom's pose in the body frame and its shape:
the mesh's vertices and faces (:class:`rerun.Mesh3D`) or the primitive (box, sphere, ellipsoid,
capsule, cylinder). Logged once; per-frame motion is only the bodies' transforms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.rotations import wxyz_to_xyzw

VISIBLE_GROUPS = 3
"""Geoms in groups ``0 .. VISIBLE_GROUPS - 1`` are drawn (MuJoCo's viewer default)."""


@dataclass(frozen=True)
class GeomAsset:
    """One visual geom: ``body`` is its MuJoCo body id, ``entity`` its path under the robot."""

    geom_id: int
    body: int
    entity: str
    pos_body_m: np.ndarray  # (3,)
    quat_body_wxyz: np.ndarray  # (4,)
    archetype: object  # a rerun archetype


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` area-weighted vertex normals of a triangle mesh."""
    tri = vertices[faces]  # (F, 3, 3)
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _archetype(model, geom: int):
    import mujoco
    import rerun as rr

    kind = mujoco.mjtGeom(model.geom_type[geom])
    size = model.geom_size[geom]
    rgba = model.geom_rgba[geom]
    if model.geom_matid[geom] >= 0:
        rgba = model.mat_rgba[model.geom_matid[geom]]
    color = (np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        vertices = model.mesh_vert[v0 : v0 + nv].astype(np.float32)
        faces = model.mesh_face[f0 : f0 + nf].astype(np.uint32)
        return rr.Mesh3D(
            vertex_positions=vertices, triangle_indices=faces,
            vertex_normals=_vertex_normals(vertices, faces), albedo_factor=color,
        )
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode="solid")
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:  # rerun's capsule starts at its origin
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]], colors=[color])
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color], fill_mode="solid")
    return None  # planes, height fields, SDFs: not part of a robot's look


def visual_geoms(model) -> list[GeomAsset]:
    """Every drawable visual geom of ``model``, in geom order."""
    assets = []
    for geom in range(model.ngeom):
        if model.geom_group[geom] >= VISIBLE_GROUPS or model.geom_rgba[geom, 3] <= 0.0:
            continue
        archetype = _archetype(model, geom)
        if archetype is None:
            continue
        body = int(model.geom_bodyid[geom])
        assets.append(
            GeomAsset(geom, body, f"geom_{geom}", model.geom_pos[geom].copy(), model.geom_quat[geom].copy(), archetype)
        )
    return assets


def log_geometry(rec, robot_root: str, model, body_entities: dict[int, str]) -> list[int]:
    """Log every visual geom once (static) under its body's entity; return the bodies that carry geometry."""
    import rerun as rr

    bodies = set()
    for asset in visual_geoms(model):
        if asset.body == 0:  # world-fixed geometry (a robot has none worth showing)
            continue
        path = f"{robot_root}/{body_entities[asset.body]}/{asset.entity}"
        rec.log(
            path,
            rr.Transform3D(translation=asset.pos_body_m, quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(asset.quat_body_wxyz))),
            asset.archetype,
            static=True,
        )
        bodies.add(asset.body)
    return sorted(bodies)

"""The robot's model with only the geoms its measures read, for the retargeter's post-IK pass.

``mj_kinematics`` places every geom of a model, visual ones too, and the pose pass copies every
geom's pose out. The measures read only the collision geometry: the lowest points and feet
(:class:`~crossbfm.robots.geometry.CollisionGeometry`: the colliding geoms, and the visual ones
standing in for a body without any), and the self-contacts (the collidable geoms). The measuring
model is the robot's MJCF or URDF compiled again without the other geoms. Bodies, joints and sites
are the same, so it takes the same ``qpos``; each geom it keeps gets MuJoCo's pose bit for bit (a
geom's pose is its body's pose and its own offset, whatever other geoms there are), and
``mj_collision`` gives the same contacts (the geoms left out collide with nothing). On G1 it keeps
38 of 71 geoms, and on the benchmark's retargeted clips the pass is 1.13x as fast (15.3 -> 13.5 µs
a frame; T1 1.07x, N1 1.14x; same process, alternating, best of 7).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from crossbfm.robots.geometry import CollisionGeometry

if TYPE_CHECKING:
    from crossbfm.robots.compiled_kinematics import KinematicTree
    from crossbfm.robots.model import RobotModel
    from crossbfm.robots.separation import SeparationScreen


@dataclass(frozen=True, eq=False)
class MeasuringModel:
    """A compiled ``mujoco.MjModel`` of a robot with only the geoms its measures read.

    Attributes:
        model: the model: the robot's bodies, joints and sites, and the geoms ``geom_ids``.
        geom_ids: ``(G,)`` the full model's id of each of its geoms (ascending).
        collision: its collision geometry (lowest points, feet).
    """

    model: object
    geom_ids: np.ndarray
    collision: CollisionGeometry

    @cached_property
    def separation(self) -> SeparationScreen | None:
        """Separating-plane screen of the model's self-contacts (built on first use), or ``None``."""
        from crossbfm.robots.separation import SeparationScreen  # imports numba: only where it is used

        return SeparationScreen.of_model(self.model)

    @cached_property
    def kinematics(self) -> KinematicTree | None:
        """The model's poses compiled (:mod:`crossbfm.robots.compiled_kinematics`; built and checked
        against ``mj_kinematics`` on first use), or ``None`` where they would not be MuJoCo's bit for bit."""
        from crossbfm.robots.compiled_kinematics import KinematicTree  # imports numba: only where it is used

        return KinematicTree.of_model(self.model)


def measured_geoms(model, collision: CollisionGeometry) -> np.ndarray:
    """``(ngeom,)`` bool: the geoms of ``model`` the measures read: those of its collision geometry
    ``collision``, every collidable one (planes too) and those of explicit ``<pair>`` elements."""
    kept = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    kept[collision.geom_ids] = True
    kept[model.pair_geom1[: model.npair]] = kept[model.pair_geom2[: model.npair]] = True
    return kept


def measuring_model(robot: RobotModel) -> MeasuringModel:
    """The measuring model of ``robot``, from its spec (:func:`~crossbfm.robots.resolve.robot_spec`)."""
    from crossbfm.robots.resolve import robot_spec

    return without_unmeasured_geoms(
        robot_spec(robot.config), robot.model, robot.collision, f"robot {robot.name!r} ({robot.config.source})"
    )


def without_unmeasured_geoms(spec, model, collision: CollisionGeometry, where: str) -> MeasuringModel:
    """``model``, compiled from ``spec`` (an ``MjSpec``, edited here), with only the geoms
    :func:`measured_geoms` keeps: ``spec`` without the others, compiled (``model`` itself where it
    keeps all). ``collision`` is ``model``'s collision geometry; a ``RuntimeError`` naming ``where``
    if the compiled model's bodies, joints, sites or kept geoms are not ``model``'s."""
    kept = measured_geoms(model, collision)
    if kept.all():
        return MeasuringModel(model, np.arange(model.ngeom), collision)
    geoms = list(spec.geoms)  # in the compiled model's order (body by body)
    if len(geoms) != model.ngeom:
        raise RuntimeError(f"{where}: its spec has {len(geoms)} geoms, its model {model.ngeom}")
    for geom, keep in zip(geoms, kept, strict=True):
        if not keep:
            spec.delete(geom)
    used_meshes = {geom.meshname for geom in spec.geoms}
    for mesh in list(spec.meshes):
        if mesh.name not in used_meshes:
            spec.delete(mesh)
    # masses enter neither kinematics nor collision: a body whose mass came from the geoms left out still compiles
    spec.compiler.boundmass = max(spec.compiler.boundmass, 1e-6)
    spec.compiler.boundinertia = max(spec.compiler.boundinertia, 1e-12)
    measuring = spec.compile()
    geom_ids = np.flatnonzero(kept)
    measuring_collision = CollisionGeometry(measuring)
    sizes = ("nq", "nbody", "njnt", "nsite")
    same = all(getattr(model, n) == getattr(measuring, n) for n in sizes) and len(geom_ids) == measuring.ngeom
    same = same and all(np.array_equal(getattr(model, n), getattr(measuring, n)) for n in _KINEMATICS)
    same = same and all(np.array_equal(getattr(model, n)[geom_ids], getattr(measuring, n)) for n in _GEOMETRY)
    if not same or not np.array_equal(geom_ids[measuring_collision.geom_ids], collision.geom_ids):
        raise RuntimeError(f"{where}: its measuring model does not match its model (geoms compiled in another order?)")
    return MeasuringModel(measuring, geom_ids, measuring_collision)


_KINEMATICS = (
    "body_parentid", "body_pos", "body_quat", "jnt_type", "jnt_bodyid", "jnt_pos", "jnt_axis", "jnt_qposadr",
    "site_bodyid", "site_pos", "site_quat",
)  # fmt: skip
"""What ``mj_kinematics`` places bodies and sites by."""

_GEOMETRY = (
    "geom_bodyid", "geom_type", "geom_size", "geom_pos", "geom_quat", "geom_contype", "geom_conaffinity",
    "geom_margin", "geom_group", "geom_rbound",
)  # fmt: skip
"""What places a geom and decides its collisions."""

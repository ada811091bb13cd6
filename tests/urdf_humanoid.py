"""A small URDF humanoid written by the tests: G1's 29 joints, link names and axes, primitive geometry.

Link frames are all aligned with the world in the zero pose (axes along x forward, y left, z up),
with G1's joint placement rounded to the centimetre, so G1's own config (``configs/g1.toml``,
minus its motors) maps it: the test config is that file with ``[model] path`` pointing here. The
torso carries a fixed ``head_link`` whose visual is an OBJ mesh named by ``package://``, so
package resolution, mesh hashing and fixed links are exercised; every other geom is a box,
cylinder or sphere.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crossbfm.robots.config import CONFIG_DIR

PACKAGE = "crossbfm_test_humanoid"
MESH = "meshes/head.obj"
HEAD_OBJ = "v -0.06 -0.06 0\nv 0.06 -0.06 0\nv 0 0.06 0\nv 0 0 0.12\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n"
"""A tetrahedron (metres)."""


@dataclass(frozen=True)
class Link:
    """A link on a joint: ``xyz`` [m] from the parent link's frame, ``axis`` of the joint, its range [rad],
    and a primitive (URDF geometry element) centred at ``geom_xyz``: visual, and collision too where
    ``collides`` (the small links between two joints of a hip, shoulder or wrist have no collision geom,
    as on G1)."""

    name: str
    parent: str
    joint: str
    xyz: tuple[float, float, float]
    axis: str
    lower: float
    upper: float
    geometry: str
    geom_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    collides: bool = True


PELVIS_BOX = '<box size="0.12 0.2 0.1"/>'
_AXES = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}


def _side(side: str, s: float) -> list[Link]:
    """One leg and one arm; ``s`` is +1 on the left, -1 on the right (ranges about x and z mirror)."""

    def mirrored(lower: float, upper: float, axis: str) -> tuple[float, float]:
        return (lower, upper) if s > 0 or axis == "y" else (-upper, -lower)

    rows = [
        ("hip_pitch", "pelvis", (0, 0.064, -0.103), "y", (-2.53, 2.88), '<sphere radius="0.04"/>', (0, 0, 0)),
        ("hip_roll", "hip_pitch", (0, 0.052, -0.03), "x", (-0.52, 2.97), '<sphere radius="0.04"/>', (0, 0, 0)),
        (
            "hip_yaw",
            "hip_roll",
            (0, 0, -0.12),
            "z",
            (-2.76, 2.76),
            '<cylinder radius="0.045" length="0.16"/>',
            (0, 0, -0.1),
        ),
        (
            "knee",
            "hip_yaw",
            (0, 0, -0.19),
            "y",
            (-0.09, 2.88),
            '<cylinder radius="0.04" length="0.26"/>',
            (0, 0, -0.15),
        ),
        ("ankle_pitch", "knee", (0, 0, -0.3), "y", (-0.87, 0.52), '<sphere radius="0.02"/>', (0, 0, 0)),
        (
            "ankle_roll",
            "ankle_pitch",
            (0, 0, -0.02),
            "x",
            (-0.26, 0.26),
            '<box size="0.2 0.08 0.03"/>',
            (0.03, 0, -0.02),
        ),
        ("shoulder_pitch", "torso_link", (0, 0.1, 0.25), "y", (-3.09, 2.67), '<sphere radius="0.04"/>', (0, 0, 0)),
        ("shoulder_roll", "shoulder_pitch", (0, 0.04, 0), "x", (-1.59, 2.25), '<sphere radius="0.035"/>', (0, 0, 0)),
        (
            "shoulder_yaw",
            "shoulder_roll",
            (0, 0.006, -0.1),
            "z",
            (-2.62, 2.62),
            '<cylinder radius="0.03" length="0.1"/>',
            (0, 0, -0.02),
        ),
        (
            "elbow",
            "shoulder_yaw",
            (0.016, 0, -0.08),
            "y",
            (-1.05, 2.09),
            '<cylinder radius="0.025" length="0.08"/>',
            (0.05, 0, 0),
        ),
        ("wrist_roll", "elbow", (0.1, 0, -0.01), "x", (-1.97, 1.97), '<sphere radius="0.02"/>', (0, 0, 0)),
        ("wrist_pitch", "wrist_roll", (0.04, 0, 0), "y", (-1.61, 1.61), '<sphere radius="0.02"/>', (0, 0, 0)),
        ("wrist_yaw", "wrist_pitch", (0.046, 0, 0), "z", (-1.61, 1.61), '<box size="0.08 0.02 0.06"/>', (0.04, 0, 0)),
    ]
    links = []
    for name, parent, (x, y, z), axis, (lower, upper), geometry, geom_xyz in rows:
        collides = name in ("hip_yaw", "knee", "ankle_roll", "shoulder_yaw", "elbow", "wrist_yaw")
        parent_link = parent if parent in ("pelvis", "torso_link") else f"{side}_{parent}_link"
        links.append(
            Link(
                f"{side}_{name}_link",
                parent_link,
                f"{side}_{name}_joint",
                (x, s * y, z),
                axis,
                *mirrored(lower, upper, axis),
                geometry,
                geom_xyz,
                collides,
            )
        )
    return links


LINKS: tuple[Link, ...] = (
    *_side("left", 1.0),
    *_side("right", -1.0),
    Link(
        "waist_yaw_link",
        "pelvis",
        "waist_yaw_joint",
        (0, 0, 0),
        "z",
        -2.62,
        2.62,
        '<sphere radius="0.03"/>',
        collides=False,
    ),
    Link(
        "waist_roll_link",
        "waist_yaw_link",
        "waist_roll_joint",
        (0, 0, 0.044),
        "x",
        -0.52,
        0.52,
        '<sphere radius="0.03"/>',
        collides=False,
    ),
    Link(
        "torso_link",
        "waist_roll_link",
        "waist_pitch_joint",
        (0, 0, 0),
        "y",
        -0.52,
        0.52,
        '<box size="0.14 0.2 0.3"/>',
        (0, 0, 0.17),
    ),
)


def _inertial(mass_kg: float) -> str:
    return (
        f'<inertial><mass value="{mass_kg}"/>'
        '<inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _geom(geometry: str, xyz: tuple[float, float, float], collides: bool = True) -> str:
    origin = f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}"/>'
    visual = f"<visual>{origin}<geometry>{geometry}</geometry></visual>"
    return visual + (f"<collision>{origin}<geometry>{geometry}</geometry></collision>" if collides else "")


def urdf_text(mesh_filename: str = f"package://{PACKAGE}/{MESH}", joint_limit: bool = True) -> str:
    """The humanoid's URDF. ``mesh_filename``: the head mesh's filename; ``joint_limit=False`` drops
    the ``<limit>`` of ``left_knee_joint``."""
    parts = [
        '<?xml version="1.0"?>',
        '<robot name="urdf_humanoid">',
        f'<link name="pelvis">{_inertial(4.0)}{_geom(PELVIS_BOX, (0, 0, 0))}</link>',
        f'<link name="head_link">{_inertial(1.0)}<visual><geometry><mesh filename="{mesh_filename}"/></geometry></visual></link>',
        '<joint name="head_joint" type="fixed"><parent link="torso_link"/><child link="head_link"/>'
        '<origin xyz="0 0 0.32"/></joint>',
    ]
    for link in LINKS:
        limit = f'<limit lower="{link.lower}" upper="{link.upper}" effort="50" velocity="20"/>'
        if not joint_limit and link.joint == "left_knee_joint":
            limit = ""
        parts.append(
            f'<link name="{link.name}">{_inertial(1.0)}{_geom(link.geometry, link.geom_xyz, link.collides)}</link>'
        )
        parts.append(
            f'<joint name="{link.joint}" type="revolute"><parent link="{link.parent}"/><child link="{link.name}"/>'
            f'<origin xyz="{link.xyz[0]} {link.xyz[1]} {link.xyz[2]}" rpy="0 0 0"/><axis xyz="{_AXES[link.axis]}"/>{limit}</joint>'
        )
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def config_text(urdf_name: str = "urdf_humanoid.urdf", name: str = "urdf_humanoid") -> str:
    """G1's config without its motors, named ``name``, with ``[model]`` on the URDF and the package folder."""
    text = (CONFIG_DIR / "g1.toml").read_text()
    text = text[: text.index("[actuators]")]
    text = text.replace('name = "g1"', f'name = "{name}"')
    model = text[text.index("[model]") : text.index("# The 8 canonical key bodies")]
    return text.replace(model, f'[model]\npath = "{urdf_name}"\npackage_dirs = ["packages"]\n\n')


def write_humanoid(folder: Path, **urdf_options: str | bool) -> Path:
    """Write the URDF, its head mesh (``packages/<PACKAGE>/meshes``) and its config into ``folder``;
    returns the config path."""
    mesh = folder / "packages" / PACKAGE / MESH
    mesh.parent.mkdir(parents=True, exist_ok=True)
    mesh.write_text(HEAD_OBJ)
    (folder / "urdf_humanoid.urdf").write_text(urdf_text(**urdf_options))
    config = folder / "urdf_humanoid.toml"
    config.write_text(config_text())
    return config

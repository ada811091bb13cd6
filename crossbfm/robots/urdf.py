"""URDF robots: load and validate a URDF with yourdfpy, and build MuJoCo and placo models of it.

A robot config whose ``[model] path`` ends in ``.urdf`` is a URDF robot. :func:`load_urdf`
parses it with yourdfpy and refuses, naming the file and the element:

* what yourdfpy's own validation rejects (a joint without a type, parent or child, ...);
* a joint that is not ``revolute``, ``prismatic`` or ``fixed`` (a ``continuous`` joint has no
  limits, and pinocchio gives it two coordinates; ``floating`` / ``planar`` joints belong to the
  root, which the toolkit adds), and a revolute or prismatic joint without ``<limit lower upper>``
  or with ``lower >= upper``;
* a mesh file that does not resolve. Mesh filenames are ``package://<package>/<file>``
  (searched in the config's ``[model] package_dirs``, then ``$ROS_PACKAGE_PATH``: in each folder
  as ``<folder>/<package>/<file>``, or ``<folder>/<file>`` when the folder is the package itself),
  ``file://`` absolute paths, or paths relative to the URDF's folder.

The loaded :class:`yourdfpy.URDF` has every mesh filename replaced by its resolved absolute path.
:func:`mujoco_spec` turns it into a ``mujoco.MjSpec`` the way the MJCF robots are: visual geoms
kept (MuJoCo's URDF import drops them by default; the viewer and the ground metrics of bodies
without collision geoms use them), links on fixed joints kept as bodies (MuJoCo fuses them by
default, and a config may name them), and a free joint ``floating_base_joint`` on the root link,
which must be the config's ``root_body``. :func:`kinematic_urdf` is the URDF placo loads: the
same links and joints without geometry, plus one fixed-joint link per IK point.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from crossbfm.errors import InputError

if TYPE_CHECKING:  # numpy loads where a kinematic copy is built: planning a run reads this module
    import numpy as np

ROS_PACKAGE_PATH_ENV = "ROS_PACKAGE_PATH"
FREE_JOINT = "floating_base_joint"
"""Name of the free joint added on the URDF's root link."""
SUPPORTED_JOINTS = ("revolute", "prismatic", "fixed")


def is_urdf(model_path: Path) -> bool:
    """Whether a resolved model file is a URDF (by its suffix)."""
    return Path(model_path).suffix.lower() == ".urdf"


def package_search_path(package_dirs: Sequence[Path]) -> tuple[Path, ...]:
    """Folders searched for ``package://`` meshes: ``package_dirs``, then ``$ROS_PACKAGE_PATH``."""
    ros = (Path(folder) for folder in os.environ.get(ROS_PACKAGE_PATH_ENV, "").split(os.pathsep) if folder)
    return (*package_dirs, *ros)


def resolve_mesh(filename: str, urdf_path: Path, package_dirs: Sequence[Path], where: str) -> Path:
    """The file a URDF mesh filename names; raises :class:`InputError` (``where`` names the
    element) listing the places tried."""
    if filename.startswith("package://"):
        package, _, rest = filename.removeprefix("package://").partition("/")
        search = package_search_path(package_dirs)
        tried = []
        for folder in search:
            inside = (folder / package / rest, folder / rest) if folder.name == package else (folder / package / rest,)
            for candidate in inside:
                if candidate.is_file():
                    return candidate.resolve()
                tried.append(str(candidate))
        raise InputError(
            f"{where}: mesh {filename!r} not found in the package folders (tried: {', '.join(tried) or 'no folder given'}); "
            f"add the folder holding package {package!r} to [model] package_dirs or ${ROS_PACKAGE_PATH_ENV}"
        )
    path = Path(filename.removeprefix("file://"))
    if not path.is_absolute():
        path = urdf_path.parent / path
    if not path.is_file():
        raise InputError(f"{where}: mesh file {path} (from {filename!r}) does not exist")
    return path.resolve()


def load_urdf(urdf_path: Path, package_dirs: Sequence[Path] = (), root_link: str | None = None):
    """Parse and validate ``urdf_path``; a ``yourdfpy.URDF`` with resolved mesh paths.

    ``root_link``: the config's root body, which must be the URDF's root link (the one that
    gets the free joint). Raises :class:`InputError` naming the file and the element.
    """
    import yourdfpy
    from lxml import etree

    urdf_path = Path(urdf_path)
    try:
        urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False)
    except (OSError, etree.XMLSyntaxError, ValueError) as exc:
        raise InputError(f"URDF {urdf_path}: cannot be parsed: {exc}") from exc
    for joint in urdf.robot.joints:
        at = f"URDF {urdf_path}: joint {joint.name!r}"
        if joint.type not in SUPPORTED_JOINTS:
            raise InputError(
                f"{at} is {joint.type}; supported joint types: {list(SUPPORTED_JOINTS)} (a continuous joint "
                f"needs type revolute with <limit lower upper>; the floating base is added on the root link)"
            )
        if joint.type == "fixed":
            continue
        limit = joint.limit
        if limit is None or limit.lower is None or limit.upper is None:
            raise InputError(
                f"{at} ({joint.type}) has no <limit lower=... upper=...>; every moving joint needs its range"
            )
        if not limit.lower < limit.upper:
            raise InputError(f"{at}: <limit> lower {limit.lower} must be below upper {limit.upper}")
    if not urdf.validate(validation_fn=lambda errors: not errors):
        raise InputError(f"URDF {urdf_path}: invalid: " + "; ".join(str(e) for e in urdf.errors))
    for link in urdf.robot.links:
        for kind, elements in (("visual", link.visuals), ("collision", link.collisions)):
            for i, element in enumerate(elements):
                mesh = element.geometry.mesh if element.geometry is not None else None
                if mesh is not None:
                    where = f"URDF {urdf_path}: link {link.name!r} {kind} #{i}"
                    mesh.filename = str(resolve_mesh(mesh.filename, urdf_path, package_dirs, where))
    root = root_link_of(urdf, urdf_path)
    if root_link is not None and root != root_link:
        raise InputError(
            f"URDF {urdf_path}: root_body {root_link!r} is not the URDF's root link {root!r}; the free joint "
            f"goes on the root link, so set root_body = {root!r}"
        )
    return urdf


def root_link_of(urdf, urdf_path: Path) -> str:
    """The one link that is no joint's child; raises :class:`InputError` unless there is exactly one."""
    children = {joint.child for joint in urdf.robot.joints}
    roots = [link.name for link in urdf.robot.links if link.name not in children]
    if len(roots) != 1:
        raise InputError(f"URDF {urdf_path}: {len(roots)} root links {roots}; a robot is one tree of links")
    return roots[0]


def mesh_files(urdf) -> list[Path]:
    """Resolved mesh files of a :func:`load_urdf` result, in link order, each once."""
    files = [
        Path(element.geometry.mesh.filename)
        for link in urdf.robot.links
        for element in (*link.visuals, *link.collisions)
        if element.geometry is not None and element.geometry.mesh is not None
    ]
    return list(dict.fromkeys(files))


def mujoco_spec(urdf, urdf_path: Path):
    """``mujoco.MjSpec`` of a :func:`load_urdf` result, with visual geoms, fixed links as bodies and a
    free joint on the root link (see the module docstring)."""
    import mujoco
    from lxml import etree

    tree = urdf.write_xml()
    extension = etree.SubElement(tree.getroot(), "mujoco")
    etree.SubElement(extension, "compiler", strippath="false", discardvisual="false", fusestatic="false")
    try:
        spec = mujoco.MjSpec.from_string(etree.tostring(tree, encoding="unicode"))
    except ValueError as exc:
        raise InputError(f"URDF {urdf_path}: MuJoCo cannot read it: {exc}") from exc
    spec.modelname = urdf.robot.name
    spec.body(root_link_of(urdf, urdf_path)).add_freejoint(name=FREE_JOINT)
    return spec


def kinematic_urdf(urdf, points: Sequence[tuple[str, str, np.ndarray]]) -> str:
    """URDF text of ``urdf`` without visual and collision geometry, plus a link per point.

    ``points``: ``(link name, parent link, offset (3,) [m] in the parent link's frame)``; each
    becomes a link on a fixed joint (pinocchio turns it into a frame).
    """
    import numpy as np
    import yourdfpy

    robot = copy.deepcopy(urdf.robot)
    for link in robot.links:
        link.visuals, link.collisions = [], []
    for name, parent, offset_m in points:
        origin = np.eye(4)
        origin[:3, 3] = offset_m
        robot.links.append(yourdfpy.Link(name=name))
        robot.joints.append(
            yourdfpy.Joint(name=f"{name}_joint", type="fixed", parent=parent, child=name, origin=origin)
        )
    return yourdfpy.URDF(robot, build_scene_graph=False, load_meshes=False).write_xml_string().decode()

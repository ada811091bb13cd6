"""Robot configs: one declarative TOML file per robot, parsed into frozen dataclasses.

A config names the robot's model (a Menagerie folder and file, or an explicit MJCF or URDF path), its
root body, its 8 key bodies, its joint -> slot map with signs (:mod:`crossbfm.robots.slots`), its
standing pose, the human -> robot body pairs the retargeter tracks with their IK weights, and its
motors (``[actuators]``, :mod:`crossbfm.robots.actuators`).
``configs/g1.toml`` is the annotated example; the README walks through adding a robot.
"""

from __future__ import annotations

import difflib
import hashlib
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from crossbfm.errors import ConfigError
from crossbfm.robots.actuators import ActuatorSpec, parse_actuators
from crossbfm.robots.slots import JOINT_SLOTS, KEY_BODIES

# fmt: off
HUMAN_JOINTS: tuple[str, ...] = (
    "Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg", "RightFoot",
    "RightToe", "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder", "LeftArm",
    "LeftForeArm", "LeftHand", "RightShoulder", "RightArm", "RightForeArm", "RightHand",
)
# fmt: on
"""Human joint vocabulary of the IK pairs (LAFAN1 names, the ingest stage's skeleton)."""

HUMAN_FRAMES: tuple[str, ...] = ("Hips", "Spine2", "LeftFoot", "RightFoot", "LeftHand", "RightHand")
"""Human joints with an orientation target (anatomical frames from joint positions; the hands from
their joint rotations, on robots with wrist joints), so an IK pair on one of them may carry an
orientation weight (see :mod:`crossbfm.retarget.targets`)."""

CONFIG_DIR = Path(__file__).parent / "configs"
ROBOT_CONFIGS_ENV = "CROSSBFM_ROBOT_CONFIGS"
"""Extra robot-config folders (``os.pathsep``-separated), searched after :data:`CONFIG_DIR`."""


@dataclass(frozen=True)
class BodyPoint:
    """A point on a robot body: the body's origin moved by ``offset_m`` (3,) in the body frame."""

    body: str
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class JointSlot:
    """Robot joint ``joint`` fills canonical slot ``slot``:
    ``slot_angle = sign * joint_angle + offset_rad`` (the offset maps a robot whose zero pose
    differs from G1's, such as T1's T-pose arms)."""

    joint: str
    slot: str
    sign: int
    offset_rad: float = 0.0


@dataclass(frozen=True)
class IKPair:
    """Track human joint ``human`` with robot point ``point`` (weights are unitless costs)."""

    human: str
    point: BodyPoint
    position_weight: float
    orientation_weight: float


@dataclass(frozen=True)
class RobotConfig:
    """One robot, as declared in its TOML file (see :func:`load_robot`).

    Attributes:
        name: Registry name (``g1``).
        description: One line.
        menagerie: Menagerie folder name (``unitree_g1``) or ``None`` with ``model_path``.
        model_file: MJCF file inside the Menagerie folder (``g1.xml``).
        model_path: Explicit MJCF or URDF (``.urdf``, :mod:`crossbfm.robots.urdf`) path (absolute,
            or relative to the config file), or ``None``.
        root_body: The floating-base body.
        key_bodies: ``(8,)`` points in :data:`KEY_BODIES` order; ``None`` where the robot has
            no such body (Berkeley Humanoid has no arms).
        joint_slots: Joint -> slot map with signs, in config order.
        standing_pose_rad: ``(joint, angle)`` pairs; unlisted joints stand at 0.
        ik_pairs: Human -> robot body pairs with IK weights.
        max_joint_speed_rad_s: Velocity limit of every joint in the IK.
        actuators: The ``[actuators]`` table (motor groups, PD design targets), or ``None``
            where the config has none (then the robot cannot become a tracker entity).
        approximate_slots: ``(slot, reason)`` pairs from ``[approximate_slots]``: slots whose
            joints cannot follow G1's conventions (an elbow about another axis), which
            ``pipeline robots check`` reports as approximate instead of failing.
        source: The TOML file read.
        sha256: Hash of the TOML file's bytes (enters content keys).
        package_dirs: ``[model] package_dirs``: folders (absolute, or relative to the config file)
            searched for a URDF's ``package://`` meshes before ``$ROS_PACKAGE_PATH``.
    """

    name: str
    description: str
    menagerie: str | None
    model_file: str
    model_path: str | None
    root_body: str
    key_bodies: tuple[BodyPoint | None, ...]
    joint_slots: tuple[JointSlot, ...]
    standing_pose_rad: tuple[tuple[str, float], ...]
    ik_pairs: tuple[IKPair, ...]
    max_joint_speed_rad_s: float
    actuators: ActuatorSpec | None
    source: Path
    sha256: str
    approximate_slots: tuple[tuple[str, str], ...] = ()
    package_dirs: tuple[str, ...] = ()

    @property
    def resolved_model_path(self) -> Path:
        """The resolved MJCF or URDF file (see :func:`crossbfm.robots.resolve.resolve_model`)."""
        from crossbfm.robots.resolve import resolve_model

        return resolve_model(self)

    @property
    def package_folders(self) -> tuple[Path, ...]:
        """``package_dirs`` as folders, relative ones against the config file's folder."""
        return tuple(self.source.parent / folder for folder in self.package_dirs)

    def load_model(self):
        """Compile the model into a ``mujoco.MjModel`` (raises ``InputError`` when unresolvable)."""
        from crossbfm.robots.resolve import compile_model

        return compile_model(self)

    def key_body(self, key: str) -> BodyPoint | None:
        return self.key_bodies[KEY_BODIES.index(key)]

    def fingerprint(self) -> dict[str, str]:
        """Content that determines results: this config's hash and the model files' hashes."""
        from crossbfm.robots.resolve import model_files_sha256

        return {"config_sha256": self.sha256, "model_sha256": model_files_sha256(self.resolved_model_path, self.package_folders)}

    def record(self) -> dict[str, str]:
        """Where this config came from, for a stage to record: name, absolute source path, sha256
        (:func:`load_recorded_robot` reads it back)."""
        return {"name": self.name, "source": str(self.source.resolve()), "sha256": self.sha256}


def config_dirs() -> tuple[Path, ...]:
    """Folders searched for robot configs by name: the shipped ``configs/``, then each folder of
    ``$CROSSBFM_ROBOT_CONFIGS`` in order."""
    extra = (Path(folder) for folder in os.environ.get(ROBOT_CONFIGS_ENV, "").split(os.pathsep) if folder)
    return (CONFIG_DIR, *extra)


def robot_config_files() -> dict[str, Path]:
    """``{name: .toml file}`` of every config found by name, sorted by name; where two folders hold
    the same name, the earlier folder of :func:`config_dirs` wins (a shipped name is never shadowed)."""
    found: dict[str, Path] = {}
    for folder in config_dirs():
        for path in sorted(folder.glob("*.toml")):
            found.setdefault(path.stem, path)
    return dict(sorted(found.items()))


def available_robots() -> tuple[str, ...]:
    """Names of the shipped robot configs (the ``configs/`` folder), sorted."""
    return tuple(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))


def load_robot(name_or_path: str | Path) -> RobotConfig:
    """A robot by name (shipped, or on ``$CROSSBFM_ROBOT_CONFIGS``) or any robot config by its ``.toml`` path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        files = robot_config_files()
        if str(name_or_path) not in files:
            raise ConfigError(
                f"unknown robot {name_or_path!r}; available: {list(files)} (shipped, and on ${ROBOT_CONFIGS_ENV}); "
                f"or give a robot config's .toml path"
            )
        path = files[str(name_or_path)]
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"robot config {path} does not exist (robots are registry names or .toml paths)") from None
    except OSError as exc:
        raise ConfigError(f"robot config {path} cannot be read: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"robot config {path}: not valid TOML: {exc}") from exc
    return _parse(data, path, hashlib.sha256(raw).hexdigest())


def load_recorded_robot(record: Mapping[str, str], where: str) -> RobotConfig:
    """The config a stage recorded with :meth:`RobotConfig.record`, read again from its source.

    Raises :class:`ConfigError` when the file is gone or its bytes changed since (``where`` names
    the record: a stage entry, a store), so a downstream command never mixes two versions.
    """
    source = Path(record["source"])
    if not source.is_file():
        raise ConfigError(
            f"{where}: robot {record['name']!r} was built from config {source}, which no longer exists; "
            f"restore it or re-run the stage with the robot's current config"
        )
    config = load_robot(source)
    if config.sha256 != record["sha256"]:
        raise ConfigError(
            f"{where}: robot {record['name']!r} config {source} changed since it was recorded "
            f"(sha256 {record['sha256'][:12]}, now {config.sha256[:12]}); re-run the pipeline to rebuild with it"
        )
    return config


def _point(value: object, where: str) -> BodyPoint:
    if isinstance(value, str):
        return BodyPoint(value)
    if isinstance(value, dict) and isinstance(value.get("body"), str):
        offset = value.get("offset_m", (0.0, 0.0, 0.0))
        if not (isinstance(offset, list | tuple) and len(offset) == 3):
            raise ConfigError(f"{where}: offset_m must be three numbers, got {offset!r}")
        return BodyPoint(value["body"], tuple(float(x) for x in offset))
    raise ConfigError(f"{where}: expected a body name or {{ body = ..., offset_m = [x, y, z] }}, got {value!r}")


def _parse(data: dict, path: Path, sha256: str) -> RobotConfig:
    where = f"robot config {path}"
    try:
        model = data["model"]
        key_table = data["key_bodies"]
        joints_table = data["joints"]
        ik_table = data["ik"]
        name = data["name"]
        root_body = data["root_body"]
    except KeyError as exc:
        raise ConfigError(f"{where}: missing required key {exc.args[0]!r}") from None
    if name != path.stem:
        raise ConfigError(f"{where}: name {name!r} must match the file name {path.stem!r}")
    unknown = sorted(set(key_table) - set(KEY_BODIES))
    if unknown:
        raise ConfigError(f"{where}: unknown [key_bodies] {unknown}; key bodies: {list(KEY_BODIES)}")
    key_bodies = tuple(
        _point(key_table[k], f"{where} [key_bodies].{k}") if k in key_table else None for k in KEY_BODIES
    )

    joint_slots = []
    for joint, value in joints_table.items():
        if not (isinstance(value, list) and len(value) in (2, 3) and value[1] in (1, -1)):
            raise ConfigError(
                f"{where}: [joints].{joint} must be [slot, sign] or [slot, sign, offset_rad] "
                f"with sign 1 or -1, got {value!r}"
            )
        if value[0] not in JOINT_SLOTS:
            raise ConfigError(f"{where}: [joints].{joint}: unknown slot {value[0]!r}; slots: {list(JOINT_SLOTS)}")
        offset = float(value[2]) if len(value) == 3 else 0.0
        joint_slots.append(JointSlot(joint, value[0], int(value[1]), offset))
    slots_seen: dict[str, str] = {}
    for js in joint_slots:
        if js.slot in slots_seen:
            raise ConfigError(f"{where}: joints {slots_seen[js.slot]!r} and {js.joint!r} both map to slot {js.slot!r}")
        slots_seen[js.slot] = js.joint

    ik_pairs = []
    for i, entry in enumerate(ik_table):
        at = f"{where} [[ik]] #{i}"
        human = entry.get("human")
        if human not in HUMAN_JOINTS:
            raise ConfigError(f"{at}: unknown human joint {human!r}; joints: {list(HUMAN_JOINTS)}")
        pos_w = float(entry.get("position_weight", 0.0))
        rot_w = float(entry.get("orientation_weight", 0.0))
        if pos_w < 0 or rot_w < 0 or pos_w + rot_w == 0:
            raise ConfigError(f"{at} ({human}): weights must be >= 0 and not both 0, got {pos_w}, {rot_w}")
        if rot_w > 0 and human not in HUMAN_FRAMES:
            raise ConfigError(
                f"{at}: orientation_weight on {human!r}, which has no anatomical frame; "
                f"orientation is available for {list(HUMAN_FRAMES)}"
            )
        ik_pairs.append(IKPair(human, _point(entry, at), pos_w, rot_w))
    if len({p.human for p in ik_pairs}) != len(ik_pairs):
        raise ConfigError(f"{where}: a human joint appears in more than one [[ik]] pair")
    if not any(p.point.body == root_body for p in ik_pairs):
        bodies = sorted({p.point.body for p in ik_pairs})
        close = difflib.get_close_matches(root_body, bodies, n=1)
        hint = (
            f"did you mean root_body = {close[0]!r}?" if close else "add an [[ik]] pair on it (usually human = 'Hips')"
        )
        raise ConfigError(
            f"{where}: root_body {root_body!r} is not the body of any [[ik]] pair (their bodies: {bodies}); {hint}"
        )

    approximate = data.get("approximate_slots", {})
    for slot, reason in approximate.items():
        if slot not in slots_seen or not isinstance(reason, str) or not reason:
            raise ConfigError(
                f"{where}: [approximate_slots].{slot} must name a slot of [joints] ({sorted(slots_seen)}) "
                f"with a reason string, got {reason!r}"
            )
    package_dirs = model.get("package_dirs", [])
    if not (isinstance(package_dirs, list) and all(isinstance(folder, str) for folder in package_dirs)):
        raise ConfigError(f"{where}: [model] package_dirs must be a list of folder paths, got {package_dirs!r}")
    speed = float(data.get("max_joint_speed_rad_s", 20.0))
    if not speed > 0:
        raise ConfigError(f"{where}: max_joint_speed_rad_s must be > 0, got {speed}")
    return RobotConfig(
        name=name,
        description=str(data.get("description", "")),
        menagerie=model.get("menagerie"),
        model_file=model.get("file", ""),
        model_path=model.get("path"),
        root_body=root_body,
        key_bodies=key_bodies,
        joint_slots=tuple(joint_slots),
        standing_pose_rad=tuple((j, float(a)) for j, a in data.get("standing_pose", {}).items()),
        ik_pairs=tuple(ik_pairs),
        max_joint_speed_rad_s=speed,
        actuators=parse_actuators(data["actuators"], where) if "actuators" in data else None,
        source=path,
        sha256=sha256,
        approximate_slots=tuple(approximate.items()),
        package_dirs=tuple(package_dirs),
    )

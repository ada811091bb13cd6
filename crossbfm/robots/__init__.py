"""Robot registry: one declarative TOML config per robot, validated against its MuJoCo model.

Public API::

    from crossbfm.robots import load_robot, available_robots, compile_robot
    config = load_robot("g1")          # RobotConfig (frozen), config.sha256, config.fingerprint()
    config.resolved_model_path         # resolved MJCF or URDF file
    model = config.load_model()        # mujoco.MjModel
    robot = compile_robot(config)      # RobotModel: validated indices, limits, standing pose
"""

from crossbfm.robots.config import (
    HUMAN_FRAMES,
    HUMAN_JOINTS,
    BodyPoint,
    IKPair,
    JointSlot,
    RobotConfig,
    available_robots,
    load_robot,
)
from crossbfm.robots.model import RobotModel, compile_robot
from crossbfm.robots.slots import JOINT_SLOTS, KEY_BODIES

__all__ = [
    "HUMAN_FRAMES", "HUMAN_JOINTS", "JOINT_SLOTS", "KEY_BODIES", "BodyPoint", "IKPair", "JointSlot",
    "RobotConfig", "RobotModel", "available_robots", "compile_robot", "load_robot",
]

"""Robot registry: one declarative TOML config per robot, validated against its MuJoCo model.

Public API::

    from crossbfm.robots import load_robot, available_robots, compile_robot
    config = load_robot("g1")          # RobotConfig (frozen), config.sha256, config.fingerprint()
    config.resolved_model_path         # resolved MJCF or URDF file
    model = config.load_model()        # mujoco.MjModel
    robot = compile_robot(config)      # RobotModel: validated indices, limits, standing pose
"""

import lazy_loader

# Loaded on first use: planning a run reads configs (robots.config) without numpy or mujoco.
__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "config": [
            "HUMAN_FRAMES", "HUMAN_JOINTS", "BodyPoint", "IKPair", "JointSlot", "RobotConfig",
            "available_robots", "load_robot",
        ],
        "model": ["RobotModel", "compile_robot"],
        "slots": ["JOINT_SLOTS", "KEY_BODIES"],
    },
)

"""The Unitree G1 MuJoCo model the G1 observation builder runs kinematics on.

Resolved through the robot registry (``crossbfm.robots``: the ``g1`` config, Menagerie
``unitree_g1/g1.xml``), the same model the retarget stage solves IK on.
"""

from __future__ import annotations

SOURCE_ROBOT = "g1"


def g1_fingerprint() -> dict[str, str]:
    """The G1 config's and model files' hashes, for unit fingerprints."""
    from crossbfm.robots.config import load_robot

    return load_robot(SOURCE_ROBOT).fingerprint()


def load_g1_model():
    """A freshly compiled ``mujoco.MjModel`` of the G1 (no floor)."""
    from crossbfm.robots.config import load_robot

    return load_robot(SOURCE_ROBOT).load_model()
